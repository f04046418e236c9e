"""Identification accuracy against the truth, by minutes of data: docs/transfer/identify_accuracy.{json,md}.

Usage: python scripts/identify_accuracy.py OUT_DIR REC=PROFILE [REC=PROFILE ...] [--minutes 1,2,3,5]
Each REC is a folder written by ``snowlane record --reality PROFILE --manual --excite`` (scripts/transfer_data.sh).
The truth (the profile) is read here, for scoring only; identification never sees it.
"""

import argparse
import json
from pathlib import Path

from snowlane.sim.reality import load_profile
from snowlane.transfer.identify import IdentifyConfig, identify

FIELDS = {"actuators.dead_time_s": ("abs", 0.010), "dynamics.max_steer_rad": ("rel", 0.05),
          "actuators.steering_offset": ("abs", 0.01), "actuators.servo_tau_s": ("rel", 0.20),
          "actuators.esc_tau_s": ("rel", 0.20)}
"""The issue's accuracy targets: dead time +-10 ms, steering gain +-5 %, offset +-0.01, lags +-20 %."""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("pairs", nargs="+")
    ap.add_argument("--minutes", default="1,2,3,5")
    a = ap.parse_args()
    rows = []
    for pair in a.pairs:
        rec, prof = pair.split("=", 1)
        truth = load_profile(prof).to_dict()
        for minutes in [float(m) for m in a.minutes.split(",")]:
            res = identify(rec, IdentifyConfig(minutes=minutes, camera_minutes=0.0))
            row = {"profile": prof, "minutes": minutes, "fit_minutes": round(res.fit_minutes, 2)}
            for f, (kind, tol) in FIELDS.items():
                part, name = f.split(".")
                t = truth[part][name]
                e = res.estimates.get(f)
                v = None if e is None else e.value
                err = None if v is None else (v - t if kind == "abs" else (v - t) / t)
                row[f] = {"truth": t, "value": v, "error": err, "ok": err is not None and abs(err) <= tol,
                          "ci95": None if e is None else [e.low, e.high]}
            row["fidelity"] = res.fidelity
            rows.append(row)
            print(json.dumps({k: (v if not isinstance(v, dict) or "error" not in v else round(v["error"], 4))
                              for k, v in row.items() if k != "fidelity"}), flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "identify_accuracy.json").write_text(json.dumps(rows, indent=1))
    head = "| profile | minutes | " + " | ".join(FIELDS) + " | yaw-rate RMSE 1 s (stock → calibrated) |"
    lines = [head, "|" + "---|" * (len(FIELDS) + 3)]
    for r in rows:
        cells = []
        for f, (kind, _) in FIELDS.items():
            c = r[f]
            if c["error"] is None:
                cells.append("—")
            else:
                err = f"{c['error'] * 1000:+.1f} ms" if f.endswith("dead_time_s") else \
                    f"{c['error']:+.4f}" if kind == "abs" else f"{c['error'] * 100:+.1f} %"
                cells.append(err + ("" if c["ok"] else " ✗"))
        fid = r["fidelity"].get("1s")
        fid_s = f"{fid['stock']['yaw_rate']:.3f} → {fid['calibrated']['yaw_rate']:.3f}" if fid else "—"
        lines.append(f"| {r['profile']} | {r['minutes']:g} | " + " | ".join(cells) + f" | {fid_s} |")
    (out / "identify_accuracy.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
