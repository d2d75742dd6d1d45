"""Pictures of handover episodes: end-effector and object paths around the boxes (matplotlib)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_episode(frames, scenario, path: Path, title: str = "") -> Path:
    """Top (x–y) and side (y–z) views of both end-effectors' and the object's true paths, with the boxes."""
    return plot_paths(np.array([f.ground_truth["ee_pos"] for f in frames]),
                      np.array([f.ground_truth["object_pos"] for f in frames]), scenario, path, title)


def plot_paths(ee: np.ndarray, obj: np.ndarray, scenario, path: Path, title: str = "") -> Path:
    """:func:`plot_episode` from the paths: end-effectors ``ee (T, 2, 3)`` and object ``obj (T, 3)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    for ax, (i, j), labels in zip(axes, ((0, 1), (1, 2)), (("x [m]", "y [m]"), ("y [m]", "z [m]"))):
        for b in scenario.obstacles:
            c, s = np.array(b.center), np.array(b.half_size)
            ax.add_patch(Rectangle((c[i] - s[i], c[j] - s[j]), 2 * s[i], 2 * s[j], color="C3", alpha=0.35,
                                   label="obstacle" if b is scenario.obstacles[0] else None))
        ax.plot(ee[:, 0, i], ee[:, 0, j], "C0-", lw=1.4, label="giver end-effector")
        ax.plot(ee[:, 1, i], ee[:, 1, j], "C2-", lw=1.4, label="receiver end-effector")
        ax.plot(obj[:, i], obj[:, j], "k--", lw=1.2, label=f"object ({scenario.object_kind})")
        for arr, col in ((ee[:, 0], "C0"), (ee[:, 1], "C2"), (obj, "k")):
            ax.plot(arr[0, i], arr[0, j], "o", color=col, ms=5)
            ax.plot(arr[-1, i], arr[-1, j], "s", color=col, ms=5)
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.set_aspect("equal")
        ax.autoscale_view()
    axes[0].set_title("top view (circle: start, square: end)")
    axes[1].set_title("side view")
    axes[1].legend(loc="best", fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_snapshot(image: np.ndarray, path: Path) -> Path:
    """Write an ``(H, W, 3)`` rendered image as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.imsave(path, image)
    return path
