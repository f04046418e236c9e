"""How close the truth-free perception error model is to the true one (docs/transfer.md).

Usage: python scripts/perception_error_check.py REC [--weights W] [--camera CAL] [--minutes M]

REC is a folder of 'snowlane record' sessions against an emulated reality. The true model is fitted on
every frame against the truth file's centreline (read here, for scoring only); the other is what
'snowlane perception error' fits from the recordings alone (self-labelled frames). Prints both as JSON.
"""

import argparse
import json

import numpy as np

from snowlane.logs.reader import read_truth
from snowlane.perception.centerline import SHIPPED_WEIGHTS, load_centerline, predict
from snowlane.perception.rectify import CameraCalibration, TwinView
from snowlane.sim.perception_error import _V
from snowlane.transfer.dataset import first_minutes, load
from snowlane.transfer.perception import _inputs
from snowlane.transfer.perception_error import fit_error_model, fit_errors


def summary(model, error_rms) -> dict:
    return {"error_rms_m": np.round(error_rms, 4).tolist(), "mean_m": np.round(model.mean_m, 4).tolist(),
            "gain_diagonal": np.diag(model.gain).round(3).tolist(),
            "noise_rms_m": np.round(model.stationary_rms_m(), 4).tolist(), "rho": round(model.rho, 3),
            "frames": model.frames}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rec")
    ap.add_argument("--weights", default="")
    ap.add_argument("--camera", default="")
    ap.add_argument("--minutes", type=float, default=0.0)
    ap.add_argument("--labels", default="hindsight", help="the truth-free fit's labels: hindsight or labeller")
    ap.add_argument("--save-true", default="", help="also write the model fitted against the truth (a diagnostic: "
                                                     "what --inputs modelled would play with a perfect fit)")
    a = ap.parse_args()
    ds = load(a.rec)
    if a.minutes:
        ds.drives = first_minutes(ds.drives, a.minutes)
    rect = TwinView(CameraCalibration.load(a.camera)) if a.camera else None
    frames, coef, pairs, prev = [], [], [], None
    for n, d in enumerate(ds.drives):
        truth = read_truth(d.source)
        for i in np.flatnonzero(d.has_frame):
            lane = truth.get(int(d.step[i]), {}).get("lane", {})
            if "c0" in lane:
                f = d.frame(int(i))
                frames.append(rect(f) if rect else f)
                coef.append([lane[f"c{k}"] for k in range(4)])
                if prev == (n, int(i) - 1):
                    pairs.append((len(coef) - 2, len(coef) - 1))
                prev = (n, int(i))
    net = load_centerline(a.weights or SHIPPED_WEIGHTS)
    y = np.array(coef) @ _V
    e = predict(net, _inputs(frames, int(net.input_hw[0]), None)) @ _V - y
    true = fit_errors(e, y, np.array(pairs).reshape(-1, 2), source=f"truth of {a.rec} (diagnostic)")
    if a.save_true:
        true.save(a.save_true)
    fitted, report = fit_error_model([a.rec], a.weights, a.camera, a.minutes, labels=a.labels)
    print(json.dumps({"points_m": [0, 0.33, 0.67, 1.0], "true": {**summary(true, np.sqrt((e ** 2).mean(0))),
                                                                   "truth_rms_m": np.sqrt((y ** 2).mean(0)).round(4).tolist()},
                      "fitted": summary(fitted, np.array(list(report["error_rms_m"].values())))}, indent=1))


if __name__ == "__main__":
    main()
