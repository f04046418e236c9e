import csv
import json

import cv2
import numpy as np
import pytest

from snowlane.cli import main


@pytest.mark.slow
def test_dataset_pairs_labels_and_town_splits(tmp_path, capsys):
    assert main(["perception", "dataset", "--snowy", "14", "--sunny", "14", "--per-episode", "4",
                 "--size", "48", "--out", str(tmp_path)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["samples"] == 28
    rows = list(csv.DictReader(open(tmp_path / "labels.csv")))
    towns = {s: {r["town"].split(":")[0] for r in rows if r["split"] == s} for s in ("train", "val", "test")}
    assert towns["val"] == {"cedar"} and towns["test"] == {"alder"} and not towns["train"] & {"cedar", "alder"}
    assert json.loads((tmp_path / "config.json").read_text())["generator"]["snowy"] == 14
    lateral, heading = [], []
    for r in rows:
        snowy, clean = cv2.imread(str(tmp_path / r["snowy"])), cv2.imread(str(tmp_path / r["clean"]))
        assert snowy.shape == clean.shape == (48, 48, 3)
        if r["snow"] == "none":
            assert np.array_equal(snowy, clean) and r["hidden_markers"] == r["hidden_in_view"] == "0"
        assert 0 <= int(r["hidden_in_view"]) <= int(r["hidden_markers"])
        c0, c1, d, phi = (float(r[k]) for k in ("c0", "c1", "d", "phi"))
        # the centreline sits at -d across the car, rotated by -phi (exactly on straights; the
        # least-squares cubic over 1.5 m bends this in tight curves)
        lateral.append(abs(c0 + d * np.cos(phi)))
        heading.append(abs(np.arctan(c1) + phi))
    assert np.median(lateral) < 0.005 and np.median(heading) < 0.03 and max(lateral) < 0.05
    assert any(r["snow"] != "none" and not np.array_equal(cv2.imread(str(tmp_path / r["snowy"])),
                                                        cv2.imread(str(tmp_path / r["clean"]))) for r in rows)
