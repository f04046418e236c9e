"""Ship the training run whose best validation return is highest (never chosen by the evaluation routes).

    python scripts/ship_best_seed.py ddpg-car runs/train/ddpg-car-s0 runs/train/ddpg-car-s1 runs/train/ddpg-car-s2

copies that run's ``policy.pt`` (its best validation checkpoint, exported) to ``src/snowlane/policies/NAME.pt``
and its ``metrics.csv``, ``config.json`` (and ``pretrain.json``, if the run has one) to
``src/snowlane/policies/NAME/``, and prints each run's best.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path


def best_validation(run: Path) -> dict:
    rows = [r for r in csv.DictReader(open(run / "metrics.csv")) if r["kind"] == "eval"]
    if not rows:
        raise SystemExit(f"{run}: no validation rows in metrics.csv")
    b = max(rows, key=lambda r: float(r["return"]))
    return {"run": str(run), "step": int(b["step"]), "return": float(b["return"]), "rmse_m": float(b["rmse_m"]),
            "departures_of_5": int(b["departures"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name")
    ap.add_argument("runs", nargs="+", type=Path)
    a = ap.parse_args()
    bests = [best_validation(r) for r in a.runs]
    chosen = max(bests, key=lambda b: b["return"])
    dest = Path(__file__).resolve().parents[1] / "src" / "snowlane" / "policies"
    shutil.copy(Path(chosen["run"]) / "policy.pt", dest / f"{a.name}.pt")
    (dest / a.name).mkdir(exist_ok=True)
    for f in ("metrics.csv", "config.json", "pretrain.json"):  # pretrain.json: runs with --pretrain-road only
        if (Path(chosen["run"]) / f).exists():
            shutil.copy(Path(chosen["run"]) / f, dest / a.name / f)
    print(json.dumps({"shipped": a.name, "chosen": chosen, "runs": bests}, indent=1))


if __name__ == "__main__":
    main()
