"""Where AR-CADPG looks: its CBAM spatial attention over frames of a curve, a junction and a hidden-marker
stretch, for one or more policies (docs/attention.png; issue: does AR-CADPG use its camera?).

Usage: python scripts/attention_figure.py --policies ar-cadpg,runs/train/ar-cadpg-kd50/best.pt [--route 0]
       [--out docs/attention.png]

Each policy drives the same evaluation route (Table II's conditions: mu 0.5, heavy snow, two hidden markers;
seed EVALUATION_SEED_BASE + route) with its own camera; the frames shown are the policy's own, chosen on its
drive by the twin's truth (this is a figure, not a metric): the sharpest curve outside junctions, the middle of
the first junction, and the middle of the first hidden-marker stretch the car passes. The map is drawn over
the frame, upsampled, brighter where the policy attends; its range (min-max) is printed in each title, since a
flat map is the sign of a policy that ignores its image.
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from snowlane.agents.registry import load_policy  # noqa: E402
from snowlane.seeds import EVALUATION_SEED_BASE  # noqa: E402
from snowlane.sim.env import LaneKeepingEnv  # noqa: E402
from snowlane.sim.town import TOWN_NAMES  # noqa: E402


def drive(policy, route: int, max_s: float = 60.0):
    """Frames, attention maps and where each was (junction, curvature, arc length) on one route."""
    env = LaneKeepingEnv(observation="image", town=TOWN_NAMES[route % len(TOWN_NAMES)], friction=0.5, snow="heavy",
                         hidden_markers=2, width=policy.image_size, height=policy.image_size, max_episode_s=max_s)
    obs, info = env.reset(seed=EVALUATION_SEED_BASE + route)
    policy.reset()
    steps = []
    while True:
        action = policy(obs)
        att = policy.attention_map()
        steps.append({"image": obs["image"], "attention": att, "s": info["progress_m"],
                      "curvature": abs(info["curvature"]),
                      "junction": bool(env.town.in_junction((info["x"], info["y"]), 0.0)[0])})
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    hidden = list(env.hidden)
    env.close()
    return steps, hidden


def pick(steps, hidden) -> dict[str, int]:
    """Indices of the sharpest curve outside junctions, the first junction's middle, a hidden stretch's middle."""
    out = {}
    road = [i for i, st in enumerate(steps) if not st["junction"]]
    if road:
        out["curve"] = max(road, key=lambda i: steps[i]["curvature"])
    junction = [i for i, st in enumerate(steps) if st["junction"]]
    if junction:
        first = [junction[0]]
        for i in junction[1:]:
            if i != first[-1] + 1:
                break
            first.append(i)
        out["junction"] = first[len(first) // 2]
    for h in sorted(hidden, key=lambda h: h["s0"]):
        inside = [i for i, st in enumerate(steps) if h["s0"] <= st["s"] <= h["s1"]]
        if inside:
            out["hidden markers"] = inside[len(inside) // 2]
            break
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", default="ar-cadpg")
    ap.add_argument("--route", type=int, default=0)
    ap.add_argument("--out", default="docs/attention.png")
    args = ap.parse_args()
    names = [p.strip() for p in args.policies.split(",") if p.strip()]
    kinds = ("curve", "junction", "hidden markers")
    fig, axes = plt.subplots(len(names), len(kinds), figsize=(3.2 * len(kinds), 3.4 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        policy = load_policy(name)
        if policy.observation != "image":
            raise SystemExit(f"{name} reads the {policy.observation} observation: no camera, no attention")
        steps, hidden = drive(policy, args.route)
        chosen = pick(steps, hidden)
        for col, kind in enumerate(kinds):
            ax = axes[row][col]
            ax.axis("off")
            if kind not in chosen:
                ax.set_title(f"{kind}: not on this drive", fontsize=8)
                continue
            st = steps[chosen[kind]]
            img, att = st["image"], st["attention"]
            h, w = img.shape[:2]
            up = np.kron(att, np.ones((-(-h // att.shape[0]), -(-w // att.shape[1]))))[:h, :w]
            ax.imshow(img)
            ax.imshow(up, cmap="inferno", alpha=0.45, extent=(0, w, h, 0), vmin=0.0, vmax=1.0)
            ax.set_title(f"{Path(name).parent.name or name}: {kind}\nattention {att.min():.2f}-{att.max():.2f}, "
                         f"s {st['s']:.1f} m", fontsize=8)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
