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


def test_a_moved_view_is_the_twin_rendered_from_that_pose_with_its_labels():
    """--view-shift-m / --view-yaw-rad: the frame is the camera placed beside and turned from the car (the same
    pixels as the car put there), its lateral error and heading error those of the moved pose, within the limits."""
    import math

    from snowlane.sim import dataset as ds
    from snowlane.sim.env import LaneKeepingEnv

    env = LaneKeepingEnv(observation="state", town="alder", snow="none", width=64, height=64)
    env.reset(seed=3)
    for _ in range(20):
        env.step(np.array([0.0, 0.5], np.float32))
    st, before = env.state, env.proj
    cfg = ds.DatasetConfig(view_shift_m=0.08, view_yaw_rad=0.12)
    rng = np.random.default_rng(0)
    poses = [ds._view_pose(st.x, st.y, st.yaw, rng, cfg) for _ in range(50)]
    side = [(-(x - st.x) * math.sin(st.yaw) + (y - st.y) * math.cos(st.yaw)) for x, y, _ in poses]
    assert max(np.abs(side)) <= 0.08 + 1e-9 and max(abs(p[2] - st.yaw) for p in poses) <= 0.12 + 1e-9
    assert max(side) > 0.05 and min(side) < -0.05  # both sides drawn
    pose = poses[0]
    frame = ds._frame(env, pose, snowy=False)
    moved = env.route.project(*pose, hint=before.index)
    assert moved.lateral_m == pytest.approx(before.lateral_m + side[0], abs=2e-3)
    assert moved.heading_rad == pytest.approx(before.heading_rad + pose[2] - st.yaw, abs=5e-3)  # the tangent moves
    env.place(*pose)
    assert np.array_equal(frame, env.camera_image(snowy=False))
    assert ds._view_pose(0.0, 0.0, 0.0, rng, ds.DatasetConfig()) is None  # off: nothing drawn
    with pytest.raises(ValueError, match="view_shift_m"):
        ds.DatasetConfig(view_shift_m=0.5).validate()
    env.close()
