"""Score the perception adaptation against an emulated reality: docs/transfer/perception.{json,md}.

Usage: python scripts/perception_transfer.py --train REC --test REC --twin REC --camera CAL --out DIR
       [--minutes 5] [--steps 800] [--twin-check 600] [--twin-tolerance 0.1] [--layers early] [--rehearsal-share 0.75] [--seed 0]
       python scripts/perception_transfer.py --label-quality REC --camera CAL   (the self-labels of REC, scored)

REC folders come from 'snowlane record'; CAL from 'snowlane camera capture' + 'snowlane camera calibrate'
of the same reality. --train is what the fine-tuning reads (never its truth), --test held-out drives of
the same reality (other seeds, another town), --twin drives of the plain twin in the same conditions.
The truth files are read here, for scoring only: lateral-offset error at 0, 0.5 and 1 m and
per-coefficient RMSE of the centreline DCNN on
  * reality frames as they come, sim-trained weights (what a car runs before any adaptation),
  * reality frames rectified by the calibration, sim-trained weights (calibration alone),
  * rectified reality frames, fine-tuned weights (calibration + fine-tuning),
  * twin frames, sim-trained and fine-tuned weights (the reference, and what fine-tuning costs there).
Gap closed = (E_before - E_after) / (E_before - E_twin), E the mean of the three offset RMSEs.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from snowlane.logs.reader import read_truth
from snowlane.perception.centerline import SHIPPED_WEIGHTS, load_centerline, predict, scores
from snowlane.perception.rectify import CameraCalibration, TwinView
from snowlane.transfer.dataset import load
from snowlane.transfer.perception import PerceptionTuneConfig, _inputs, fine_tune_perception
from snowlane.transfer.selflabel import SelfLabelConfig, self_label

P = np.polynomial.polynomial


def truth_frames(rec: str, every: int = 3, limit: int = 1500):
    """Frames of a recording with their true centreline coefficients (from its truth file)."""
    ds = load(rec)
    frames, coef = [], []
    for d in ds.drives:
        truth = read_truth(d.source)
        for i in np.flatnonzero(d.has_frame)[::every]:
            lane = truth.get(int(d.step[i]), {}).get("lane", {})
            if "c0" in lane:
                frames.append(d.frame(int(i)))
                coef.append([lane[f"c{k}"] for k in range(4)])
    return frames[:limit], np.array(coef[:limit], float)


def score(weights: str, frames, coef) -> dict:
    model = load_centerline(weights)
    return scores(predict(model, _inputs(frames, int(model.input_hw[0]), None)), coef)


BANDS = {"right, sharp": (-np.inf, -0.3), "right": (-0.3, -0.08), "straight": (-0.08, 0.08), "left": (0.08, 0.3),
         "left, sharp": (0.3, np.inf)}
"""Road curvature 2 c2 of the true centreline (1/m; < 0: bending right)."""


def label_quality(rec: str, rectify, camera, every: int = 3) -> dict:
    """How good the self-labels are (on drives whose truth we have): offset RMSE and mean error at 0, 0.5 and 1 m
    ahead, for the labeller's own labels and the carried ones, over all frames and per band of road curvature."""
    ds = load(rec)
    lab = self_label(ds, SelfLabelConfig(every=every), camera=camera, transform=rectify)
    err = {False: [], True: []}
    bend = {False: [], True: []}
    for n, i, c, carried in zip(lab.drive, lab.index, lab.coefficients, lab.carried):
        d = ds.drives[n]
        lane = _truth_cache(d.source).get(int(d.step[i]), {}).get("lane", {})
        if "c0" in lane:
            g = [lane[f"c{k}"] for k in range(4)]
            err[bool(carried)].append(P.polyval([0.0, 0.5, 1.0], c) - P.polyval([0.0, 0.5, 1.0], g))
            bend[bool(carried)].append(2 * g[2])
    out = {"frames": lab.counts["frames"], "labelled": lab.counts["labelled"], "carried": lab.counts["carried"],
           "rejected": lab.counts["rejected"]}
    at = ("0", "0.5", "1")
    for carried, e in err.items():
        e, k = np.array(e).reshape(-1, 3), np.array(bend[carried])
        row = {"n": len(e), "offset_rmse_m": dict(zip(at, np.sqrt((e ** 2).mean(0)).tolist())) if len(e) else None,
               "bands": {}}
        for name, (lo, hi) in BANDS.items():
            b = e[(k >= lo) & (k < hi)]
            if len(b):
                row["bands"][name] = {"n": len(b), "offset_rmse_m": dict(zip(at, np.sqrt((b ** 2).mean(0)).tolist())),
                                      "mean_error_m": dict(zip(at, b.mean(0).tolist()))}
        out["carried" if carried else "labeller"] = row
    return out


_TRUTH: dict = {}


def _truth_cache(source: str) -> dict:
    if source not in _TRUTH:
        _TRUTH[source] = read_truth(source)
    return _TRUTH[source]


def mean_offset(s: dict) -> float:
    return float(np.mean(list(s["offset_rmse_m"].values())))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--label-quality", metavar="REC", help="only score the self-labels of REC (with --camera) and exit")
    for k in ("--train", "--test", "--twin", "--camera", "--out"):
        ap.add_argument(k, required=k == "--camera")
    d = PerceptionTuneConfig()  # the command's own defaults, so the script scores what users get
    for name in ("minutes", "steps", "lr", "l2sp", "rehearsal", "twin_check", "layers", "rehearsal_share", "seed",
                 "twin_tolerance", "shift_m", "shift_yaw_rad", "bend", "snow"):
        value = getattr(d, name)
        ap.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    ap.add_argument("--hindsight", action=argparse.BooleanOptionalAction, default=d.hindsight)
    a = ap.parse_args()
    if a.label_quality:
        rectify = TwinView(CameraCalibration.load(a.camera))
        first = next(load(a.label_quality).frames())[2]
        print(json.dumps(label_quality(a.label_quality, rectify, rectify.rectifier(first.shape[1], first.shape[0]).target,
                                       every=1), indent=1))
        return
    if not (a.train and a.test and a.twin and a.out):
        ap.error("--train, --test, --twin and --out are needed (or --label-quality REC)")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    real, real_coef = truth_frames(a.test)
    twin, twin_coef = truth_frames(a.twin)
    h, w = real[0].shape[:2]
    rectify = TwinView(CameraCalibration.load(a.camera))
    camera = rectify.rectifier(w, h).target
    real_rect = [rectify(f) for f in real]
    lq = label_quality(a.test, rectify, camera)
    print("self-label quality", json.dumps(lq), flush=True)
    weights = str(out / "centerline.pt")
    cfg = PerceptionTuneConfig(out=weights, minutes=a.minutes, steps=a.steps, lr=a.lr, rehearsal=a.rehearsal,
                               rehearsal_share=a.rehearsal_share, layers=a.layers, twin_check=a.twin_check,
                               twin_tolerance=a.twin_tolerance, camera_calibration=a.camera, seed=a.seed, l2sp=a.l2sp,
                               hindsight=a.hindsight, shift_m=a.shift_m, shift_yaw_rad=a.shift_yaw_rad, bend=a.bend,
                               snow=a.snow)
    tune = fine_tune_perception(a.train, cfg, progress=print)
    sim = str(SHIPPED_WEIGHTS)
    rows = {"reality, raw frames, sim-trained": score(sim, real, real_coef),
            "reality, rectified, sim-trained": score(sim, real_rect, real_coef),
            "reality, rectified, fine-tuned": score(weights, real_rect, real_coef),
            "twin, sim-trained": score(sim, twin, twin_coef),
            "twin, fine-tuned": score(weights, twin, twin_coef)}
    e = {k: mean_offset(v) for k, v in rows.items()}
    gap = e["reality, raw frames, sim-trained"] - e["twin, sim-trained"]
    res = {"frames": {"reality": len(real), "twin": len(twin)}, "label_quality": lq,
           "tune": {k: tune[k] for k in ("labels", "frames_labelled", "train_frames", "minutes", "wall_s",
                                                        "kept", "twin_check_error_m", "held_out_label_error_m")},
           "scores": rows, "mean_offset_rmse_m": e,
           "gap_closed": {"calibration only": (e["reality, raw frames, sim-trained"] - e["reality, rectified, sim-trained"]) / gap,
                          "calibration + fine-tuning": (e["reality, raw frames, sim-trained"]
                                                        - e["reality, rectified, fine-tuned"]) / gap} if gap > 0 else None,
           "twin_change": e["twin, fine-tuned"] / e["twin, sim-trained"] - 1}
    (out / "perception.json").write_text(json.dumps(res, indent=1))
    lines = ["| frames, weights | offset RMSE 0 m | 0.5 m | 1 m | c0 | c1 | c2 | c3 |", "|---|---|---|---|---|---|---|---|"]
    for name, s in rows.items():
        o, r = s["offset_rmse_m"], s["rmse"]
        lines.append(f"| {name} | {o['0'] * 100:.2f} cm | {o['0.5'] * 100:.2f} cm | {o['1'] * 100:.2f} cm | "
                     f"{r['c0']:.4f} | {r['c1']:.4f} | {r['c2']:.4f} | {r['c3']:.4f} |")
    (out / "perception.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(json.dumps({k: res[k] for k in ("gap_closed", "twin_change")}))


if __name__ == "__main__":
    main()
