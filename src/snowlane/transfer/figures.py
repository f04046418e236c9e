"""Figures and rerun recordings of the transfer steps (what a person looks at to trust them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snowlane.plotting import pyplot


def fidelity_figure(res, path: str | Path) -> str:
    """Held-out windows: measured yaw rate and speed against the stock and the calibrated twin's replays, and
    the RMSE per horizon."""
    plt = pyplot()
    traces = [res.traces[k] for k in sorted(res.traces)]
    n = len(traces)
    fig, axes = plt.subplots(3, max(n, 1), figsize=(3.6 * max(n, 1), 8.2), squeeze=False)
    colours = {"measured": "black", "stock": "tab:red", "calibrated": "tab:blue"}
    for j, tr in enumerate(traces):
        for i, (key, unit) in enumerate((("yaw_rate", "yaw rate (rad/s)"), ("speed", "speed (m/s)"))):
            ax = axes[i][j]
            ax.plot(tr["t"], tr[key], color=colours["measured"], lw=1.0, label="recorded (T265)")
            ax.plot(tr["t"], tr[f"stock_{key}"], color=colours["stock"], lw=1.2, label="stock twin")
            ax.plot(tr["t"], tr[f"calibrated_{key}"], color=colours["calibrated"], lw=1.2, label="calibrated twin")
            ax.set_xlabel("s into the held-out window")
            if j == 0:
                ax.set_ylabel(unit)
            if i == 0 and j == 0:
                ax.legend(fontsize=8)
            ax.set_title(f"window {j + 1}", fontsize=9)
    for j in range(max(n, 1)):
        axes[2][j].axis("off")
    ax = fig.add_subplot(3, 2, 5)
    hs = list(res.fidelity)
    x = np.arange(len(hs))
    for k, name in enumerate(("stock", "calibrated")):
        ax.bar(x + (k - 0.5) * 0.38, [res.fidelity[h][name]["yaw_rate"] for h in hs], 0.38, color=colours[name], label=name)
    ax.set_xticks(x, [f"{h} horizon" for h in hs])
    ax.set_ylabel("yaw-rate RMSE (rad/s)")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(3, 2, 6)
    for k, name in enumerate(("stock", "calibrated")):
        ax.bar(x + (k - 0.5) * 0.38, [res.fidelity[h][name]["speed"] for h in hs], 0.38, color=colours[name], label=name)
    ax.set_xticks(x, [f"{h} horizon" for h in hs])
    ax.set_ylabel("speed RMSE (m/s)")
    fig.suptitle(f"open-loop replay of held-out commands ({res.minutes:.1f} min recorded, {res.fit_minutes:.1f} fitted)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def fidelity_rrd(res, path: str | Path) -> str:
    """The same traces as a rerun recording (``snowlane review``): one timeline per held-out window."""
    import rerun as rr
    import rerun.blueprint as rrb

    from snowlane.logs.rerun_log import compact_rrd

    units = {"yaw_rate": "rad/s", "speed": "m/s"}
    views = [rrb.Vertical(*(rrb.TimeSeriesView(origin=f"window_{j + 1}/{key}", name=f"window {j + 1}: {key} ({unit}), "
                                               "recorded / stock / calibrated twin") for key, unit in units.items()))
             for j in sorted(res.traces)]
    rec = rr.RecordingStream("snowlane-identify")
    rec.save(str(path), default_blueprint=rrb.Blueprint(rrb.Horizontal(*views) if views else rrb.Horizontal(),
                                                        rrb.TimePanel(timeline="window_s"), collapse_panels=True))
    for j in sorted(res.traces):
        tr = res.traces[j]
        for i, t in enumerate(tr["t"]):
            rec.set_time("window_s", duration=float(t))
            rec.set_time("sample", sequence=j * 100_000 + i)
            for key in ("yaw_rate", "speed"):
                rec.log(f"window_{j + 1}/{key}/recorded", rr.Scalars(float(tr[key][i])))
                rec.log(f"window_{j + 1}/{key}/stock", rr.Scalars(float(tr[f"stock_{key}"][i])))
                rec.log(f"window_{j + 1}/{key}/calibrated", rr.Scalars(float(tr[f"calibrated_{key}"][i])))
    rec.flush()
    rec.disconnect()
    compact_rrd(path)
    return str(path)
