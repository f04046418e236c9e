"""The sim->real gap tables from `snowlane eval --json` results (scripts/reality_gap.sh writes them).

    python scripts/gap_table.py ablation-profiles runs/gap/ablation   # one profile file per effect group
    python scripts/gap_table.py table runs/gap                          # markdown: one row per profile x controller

The ablation profiles are the twin with one group of jetracer-tatami's effects switched on.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from snowlane.sim.reality import TATAMI, TWIN, CameraProfile, TrackProfile

_CAM = CameraProfile()
GROUPS = {
    "dynamics": lambda: dataclasses.replace(TWIN, dynamics=TATAMI.dynamics),
    "actuators": lambda: dataclasses.replace(TWIN, actuators=TATAMI.actuators),
    "camera-geometry": lambda: dataclasses.replace(TWIN, camera=dataclasses.replace(
        _CAM, **{k: getattr(TATAMI.camera, k) for k in ("hfov_deg", "capture_aspect", "k1", "k2", "mount_height_m",
                                                         "mount_forward_m", "pitch_deg", "yaw_deg", "roll_deg")})),
    "camera-image": lambda: dataclasses.replace(TWIN, camera=dataclasses.replace(
        _CAM, **{k: getattr(TATAMI.camera, k) for k in ("exposure", "gamma", "white_balance", "vignetting", "noise",
                                                         "motion_blur_s", "jpeg_quality")})),
    "camera-timing": lambda: dataclasses.replace(TWIN, camera=dataclasses.replace(
        _CAM, **{k: getattr(TATAMI.camera, k) for k in ("latency_s", "jitter_s", "drop_rate")})),
    "track-surface": lambda: dataclasses.replace(TWIN, track=dataclasses.replace(
        TrackProfile(), surface="tatami", line_rgb=TATAMI.track.line_rgb, line_width_m=TATAMI.track.line_width_m)),
    "track-features": lambda: dataclasses.replace(TWIN, track=dataclasses.replace(
        TrackProfile(), **{k: getattr(TATAMI.track, k) for k in ("glare_spots", "occluders", "missing_segments",
                                                                  "oil_patches", "oil_mu")})),
    "track-friction": lambda: dataclasses.replace(TWIN, track=dataclasses.replace(TrackProfile(), mu=TATAMI.track.mu)),
}


def write_ablation(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, make in GROUPS.items():
        p = dataclasses.replace(make(), name=f"tatami-{name}")
        (folder / f"{name}.json").write_text(p.to_json())
        print(folder / f"{name}.json")


def _row(res: dict) -> str:
    ci = res["ci95"]
    km = res["distance_km"]
    return (f"| {res['policy']} | {res['rmse_m']:.4f} [{ci['rmse_m'][0]:.4f}, {ci['rmse_m'][1]:.4f}] | "
            f"{res['nrmse']:.3f} | {res['departures']} ({res['departures'] / km if km else float('nan'):.1f}) | "
            f"{res['completion']:.2f} [{ci['completion'][0]:.2f}, {ci['completion'][1]:.2f}] |")


def table(folder: Path) -> str:
    out = []
    for profile in sorted(p for p in folder.rglob("*") if p.is_dir()):
        rows = [r for r in (json.loads(f.read_text()) for f in sorted(profile.glob("*.json"))) if "ci95" in r]
        if not rows:  # not a folder of eval results (e.g. the ablation's profile files)
            continue
        r0 = rows[0]
        out += [f"\n**{profile.name}** — {r0['routes']} routes, seeds {r0['seeds'][0]}..{r0['seeds'][1]}, "
                f"{r0['config']['max_route_s']:.0f} s each at most, inputs {r0['inputs']}; mean [95 % bootstrap CI]",
                "", "| controller | RMSE (m) | nRMSE | departures (per km) | completion |", "| --- | --- | --- | --- | --- |"]
        out += [_row(r) for r in rows]
    return "\n".join(out)


if __name__ == "__main__":
    cmd, folder = sys.argv[1], Path(sys.argv[2])
    if cmd == "ablation-profiles":
        write_ablation(folder)
    elif cmd == "table":
        print(table(folder))
    else:
        raise SystemExit(f"unknown command {cmd!r}: ablation-profiles or table")
