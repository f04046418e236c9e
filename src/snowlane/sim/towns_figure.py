"""A figure of the named towns: road textures with lane centrelines and junction connectors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snowlane.plotting import pyplot
from snowlane.sim.texture import town_texture
from snowlane.sim.town import TOWN_NAMES, load_town


def draw_towns(out: str, names: tuple[str, ...] = TOWN_NAMES) -> str:
    plt = pyplot()

    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 5))
    for ax, name in zip(np.atleast_1d(axes), names):
        town = load_town(name)
        tex, _ = town_texture(name, 0.02, winter=False)
        xmin, ymin, xmax, ymax = town.bounds
        ax.imshow(tex, extent=(xmin, xmin + tex.shape[1] * 0.02, ymax - tex.shape[0] * 0.02, ymax))
        for c in town.connectors:
            ax.plot(c.path.x, c.path.y, color="tab:orange", lw=0.6)
        for lane in town.lanes:
            ax.plot(lane.path.x, lane.path.y, color="tab:blue", lw=0.6)
        junctions = [town.node_degree(n) for n in range(len(town.spec.nodes))]
        ax.set_title(f"{name}: {len(town.spec.roads)} roads, "
                     f"{junctions.count(3)}x 3-way, {junctions.count(4)}x 4-way")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.suptitle("snowlane towns (1:10 scale; blue: lane centrelines, orange: junction connectors)")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
