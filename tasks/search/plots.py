"""The figure of a search episode: trajectories coloured by time over the arena, and the drone's map."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def representative(traces) -> int:
    """Index of the episode whose efficiency is the median's (the first such)."""
    eff = np.array([t.metrics.efficiency for t in traces])
    return int(np.argmin(np.abs(eff - np.median(eff))))


def plot_episode(trace, path: Path, *, title: str = "", max_steps: int | None = None) -> None:
    """Left: the arena with both robots' paths coloured by step, targets (numbered, by collection
    step), obstacles and the occupancy map estimate underneath. Right: the map entropy over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11.5, 5.2), gridspec_kw={"width_ratios": [1.15, 1]})
    occ = np.clip(trace.occupancy, 0, 1)
    # grey unexplored, red free, green occupied (appendix D.1's colours), faded under the paths
    rgb = np.zeros(occ.shape + (3,))
    explored = np.abs(occ - 0.5) * 2
    rgb[..., 0] = 0.5 * (1 - explored) + explored * (1 - occ) * 0.9
    rgb[..., 1] = 0.5 * (1 - explored) + explored * occ * 0.8
    rgb[..., 2] = 0.5 * (1 - explored)
    ax.imshow(rgb, origin="lower", extent=(-1, 1, -1, 1), alpha=0.35, interpolation="nearest")
    steps = len(trace.ground)
    norm = plt.Normalize(0, max(steps - 1, 1))
    for xy, cmap, label in ((trace.quadrotor, "Blues", "quadrotor"), (trace.ground, "plasma", "ground robot")):
        seg = np.stack([xy[:-1], xy[1:]], 1)
        lc = LineCollection(seg, cmap=cmap, norm=norm, linewidths=2.2 if label == "ground robot" else 1.4)
        lc.set_array(np.arange(len(seg)))
        ax.add_collection(lc)
        ax.plot(*xy[0], "o", color=plt.get_cmap(cmap)(0.3), ms=6, label=f"{label} start")
    for k, o in enumerate(trace.obstacles):
        ax.add_patch(plt.Circle(o, 0.1, color="0.2", alpha=0.8, label="obstacle" if k == 0 else None))
    for i, t in enumerate(trace.targets):
        at = trace.metrics.collected_at[i]
        ax.add_patch(plt.Circle(t, 0.05, color="green" if at >= 0 else "orange", zorder=3))
        ax.annotate(f"{i}" + (f" @{at}" if at >= 0 else " (missed)"), t, xytext=(4, 4), textcoords="offset points",
                    fontsize=8)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="plasma"), ax=ax, label="step (ground robot)")
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="lower left", fontsize=7)
    m = trace.metrics
    ax.set_title(f"{title}: {m.found}/{m.targets} found, efficiency {m.efficiency:.2f}", fontsize=10)
    bx.plot(trace.map_entropy, color="C0")
    for at in m.collected_at:
        if at >= 0:
            bx.axvline(at, color="green", lw=0.8, alpha=0.6)
    bx.set_xlabel("step")
    bx.set_ylabel("expected map entropy [nats]")
    bx.set_title("goal 'minimise map uncertainty' (green: collections)", fontsize=10)
    if max_steps:
        bx.set_xlim(0, max_steps)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
