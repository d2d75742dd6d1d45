"""The figure of a pressure-plate episode: time-coloured trajectories over the two rooms, and the stage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from wtfg.tasks.pressure_plate.stage import robots_at_goal


def representative(traces) -> int:
    """Index of the episode whose stage fraction is the median's (the first such)."""
    f = np.array([t.metrics.stage_fraction for t in traces])
    return int(np.argmin(np.abs(f - np.median(f))))


def plot_episode(trace, path: Path, env, *, title: str = "") -> None:
    """Left: the arena (wall, door gap, plates, goal zone, obstacles) with every robot's path coloured
    by step. Right: the stage, the door state and the number of robots at the goal over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11.5, 5.2), gridspec_kw={"width_ratios": [1.15, 1]})
    t = trace.truth
    h, w = env.door_width / 2, env.wall_thickness
    for y0, y1 in ((-2.0, env.door_y - h), (env.door_y + h, 2.0)):
        ax.add_patch(plt.Rectangle((-w / 2, y0), w, y1 - y0, color="0.3"))
    ax.add_patch(plt.Rectangle((-w / 2, env.door_y - h), w, 2 * h, color="orange", alpha=0.35, label="door gap"))
    for name, colour in (("plate_left", "green"), ("plate_right", "green")):
        ax.add_patch(plt.Circle(t[name], env.plate_radius, color=colour, alpha=0.6,
                                label="plates" if name == "plate_left" else None))
    ax.add_patch(plt.Circle(t["goal"], env.goal_radius, color="gold", alpha=0.6, label="goal zone"))
    for k, o in enumerate(t["obstacles"]):
        ax.add_patch(plt.Circle(o, env.obstacle_radius, color="0.2", label="obstacle" if k == 0 else None))
    steps = len(trace.robots)
    norm = plt.Normalize(0, max(steps - 1, 1))
    seg = np.stack([trace.quadrotor[:-1], trace.quadrotor[1:]], 1)
    lc = LineCollection(seg, cmap="Blues", norm=norm, linewidths=1.0, alpha=0.7)
    lc.set_array(np.arange(len(seg)))
    ax.add_collection(lc)
    for i in range(trace.robots.shape[1]):
        xy = trace.robots[:, i]
        seg = np.stack([xy[:-1], xy[1:]], 1)
        lc = LineCollection(seg, cmap="plasma", norm=norm, linewidths=2.2)
        lc.set_array(np.arange(len(seg)))
        ax.add_collection(lc)
        ax.plot(*xy[0], "o", color="C3", ms=5)
        ax.annotate(str(i), xy[0], xytext=(4, 4), textcoords="offset points", fontsize=8)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="plasma"), ax=ax, label="step")
    ax.set_xlim(-2, 2)
    ax.set_ylim(-2, 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="lower left", fontsize=7)
    m = trace.metrics
    ax.set_title(f"{title}: stage {m.stage}/3, {'success' if m.success else 'no success'}, {m.steps} steps",
                 fontsize=10)
    bx.step(np.arange(steps), trace.stages, where="post", color="C0", label="stage")
    bx.fill_between(np.arange(steps), 0, np.asarray(trace.door_open, dtype=float) * 0.3, step="post",
                    color="orange", alpha=0.4, label="door open")
    at_goal = robots_at_goal(trace.robots, np.asarray(t["goal"]), env.goal_reach).sum(1)
    bx.plot(at_goal, color="gold", lw=1.2, label="robots at the goal")
    bx.set_xlabel("step")
    bx.set_ylim(-0.1, max(3.2, trace.robots.shape[1] + 0.2))
    bx.legend(loc="upper left", fontsize=8)
    bx.set_title("stage machine, door and goal over time", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
