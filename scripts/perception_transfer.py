"""Score 'snowlane fine-tune perception' against an emulated reality: docs/transfer/perception.{json,md}.

Usage: python scripts/perception_transfer.py --train REC --test REC --twin REC --out DIR [--minutes 5] [--steps 800]

REC folders come from 'snowlane record' (scripts/transfer_data.sh): --train is what the fine-tuning reads
(never its truth), --test held-out drives of the same reality (other seeds, another town), --twin drives of
the plain twin. The truth files are read here, for scoring only: lateral-offset error at 0, 0.5 and 1 m and
per-coefficient RMSE of the centreline DCNN, before and after, raw frames and desnowed.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from snowlane.logs.reader import read_truth
from snowlane.perception.centerline import SHIPPED_WEIGHTS, load_centerline, predict, scores
from snowlane.perception.desnow import SHIPPED_WEIGHTS as DESNOW_WEIGHTS
from snowlane.perception.desnow import load_desnow
from snowlane.transfer.dataset import load
from snowlane.transfer.perception import PerceptionTuneConfig, _inputs, fine_tune_perception
from snowlane.transfer.selflabel import SelfLabelConfig, self_label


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


def score(weights: str, frames, coef, desnow) -> dict:
    model = load_centerline(weights)
    x = _inputs(frames, int(model.input_hw[0]), desnow)
    return scores(predict(model, x), coef)


def main() -> None:
    ap = argparse.ArgumentParser()
    for k in ("--train", "--test", "--twin", "--out"):
        ap.add_argument(k, required=True)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--steps", type=int, default=800)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    desnow_net = load_desnow(DESNOW_WEIGHTS)
    sets = {"reality": truth_frames(a.test), "twin": truth_frames(a.twin)}
    # how good are the self-labels? (scored on the held-out reality drives, whose truth we have)
    ds = load(a.test)
    lab = self_label(ds, SelfLabelConfig(every=3))
    truth = {}
    for d in ds.drives:
        truth[d.source] = read_truth(d.source)
    err = []
    for n, i, c, carried in zip(lab.drive, lab.index, lab.coefficients, lab.carried):
        d = ds.drives[n]
        lane = truth[d.source].get(int(d.step[i]), {}).get("lane", {})
        if "c0" in lane:
            err.append((carried, c[0] + 0.5 * c[1] + 0.25 * c[2] + 0.125 * c[3]
                        - (lane["c0"] + 0.5 * lane["c1"] + 0.25 * lane["c2"] + 0.125 * lane["c3"])))
    err = np.array(err, float).reshape(-1, 2)
    label_quality = {"frames": lab.counts["frames"], "labelled": lab.counts["labelled"], "carried": lab.counts["carried"],
                     "rejected": lab.counts["rejected"],
                     "offset_0.5m_rmse_m": {"labeller": float(np.sqrt(np.mean(err[err[:, 0] == 0, 1] ** 2))) if len(err) else None,
                                            "carried": float(np.sqrt(np.mean(err[err[:, 0] == 1, 1] ** 2)))
                                            if (err[:, 0] == 1).any() else None}}
    print("self-label quality", json.dumps(label_quality), flush=True)
    res = {"label_quality": label_quality, "frames": {k: len(v[0]) for k, v in sets.items()}, "runs": {}}
    for mode in ("raw", "desnowed"):
        dn = desnow_net if mode == "desnowed" else None
        weights = str(out / f"centerline-{mode}.pt")
        tune = fine_tune_perception(a.train, PerceptionTuneConfig(out=weights, desnow=dn is not None, minutes=a.minutes,
                                                                  steps=a.steps), progress=print)
        row = {"tune": {k: tune[k] for k in ("labels", "frames_labelled", "train_frames", "minutes", "wall_s")}}
        for name, (frames, coef) in sets.items():
            row[name] = {"before": score(str(SHIPPED_WEIGHTS), frames, coef, dn), "after": score(weights, frames, coef, dn)}
        before, after = row["reality"]["before"], row["reality"]["after"]
        twin_b, twin_a = row["twin"]["before"], row["twin"]["after"]
        mean = lambda s: float(np.mean(list(s["offset_rmse_m"].values())))  # noqa: E731
        gap = mean(before) - mean(twin_b)
        row["gap_closed"] = (mean(before) - mean(after)) / gap if gap > 0 else None
        row["twin_change"] = mean(twin_a) / mean(twin_b) - 1
        res["runs"][mode] = row
        print(mode, json.dumps({k: row[k] for k in ("gap_closed", "twin_change")}), flush=True)
    (out / "perception.json").write_text(json.dumps(res, indent=1))
    lines = ["| frames | weights | offset RMSE 0 m | 0.5 m | 1 m | c0 | c1 | c2 | c3 |", "|---|---|---|---|---|---|---|---|---|"]
    for mode, row in res["runs"].items():
        for name in ("reality", "twin"):
            for when in ("before", "after"):
                s = row[name][when]
                o, r = s["offset_rmse_m"], s["rmse"]
                lines.append(f"| {name} ({mode}) | {'sim-trained' if when == 'before' else 'fine-tuned'} | "
                             f"{o['0'] * 100:.2f} cm | {o['0.5'] * 100:.2f} cm | {o['1'] * 100:.2f} cm | "
                             f"{r['c0']:.4f} | {r['c1']:.4f} | {r['c2']:.4f} | {r['c3']:.4f} |")
        lines.append(f"| gap closed ({mode}) | {row['gap_closed'] * 100 if row['gap_closed'] is not None else float('nan'):.0f} % "
                     f"| twin change {row['twin_change'] * 100:+.1f} % | | | | | | |")
    (out / "perception.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
