"""The pressure plate's evidence reader (``wtfg evidence pressure-plate``).

``pressure-plate`` (``wtfg demos pressure-plate``): one row per step and ground robot; the choice
  is the E.3 expert's target among the robot's four goals (plate left, plate right, door, goal),
  the gradients those goals' ``∇_a g_k`` ``(4, 2)``, available where the goal is. Rows whose
  labelled goal is unavailable (the expert may assign a plate the quadrotor has not mapped yet) are
  dropped: no path-selecting class can explain them. The task context is the robot's KNN features
  (:data:`wtfg.tasks.pressure_plate.knn.FEATURES`: own position, plates, goal, door flag, teammate
  fraction and plate margins); the raw observation what an end-to-end policy reads instead: the
  robot's identifier ``(2r+1)/(2N)``, its position, its teammates' positions (in robot order),
  the plates, the goal and the door flag — the positions without the engineered margins.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from wtfg.evidence.dataset import PolicyDataset
from wtfg.evidence.tasks import load_demos, select_rows, selector_dataset


def pressure_plate_raw(d: dict[str, np.ndarray]) -> np.ndarray:
    """``(M, 1 + 2N + 7)`` per row: robot identifier, own position, teammates' positions, plates, goal, door flag.

    ``d`` holds the ``episode``, ``step``, ``robot`` and ``features`` columns of a pressure-plate
    ``demos.npz`` (the teammates' positions are their own rows' ``x, y`` at the same episode and step).
    """
    from wtfg.tasks.pressure_plate.knn import FEATURES

    col = {name: i for i, name in enumerate(FEATURES)}
    robot = d["robot"].astype(int)
    n = int(robot.max()) + 1
    feats = d["features"]
    xy = feats[:, [col["x"], col["y"]]]
    key = d["episode"].astype(np.int64) * (int(d["step"].max()) + 1) + d["step"].astype(np.int64)
    positions: dict[int, np.ndarray] = {}
    for k, r, p in zip(key.tolist(), robot.tolist(), xy):
        positions.setdefault(k, np.full((n, 2), np.nan))[r] = p
    team = np.stack([positions[k] for k in key.tolist()])  # (M, N, 2)
    if np.isnan(team).any():
        bad = int(np.flatnonzero(np.isnan(team).any(axis=(1, 2)))[0])
        raise ValueError(f"row {bad}: a step misses some robot's row; pressure-plate demos hold every robot at every "
                         "step — record them again with `wtfg demos pressure-plate`")
    mates = np.stack([np.delete(team[m], r, axis=0).ravel() for m, r in enumerate(robot)]) if n > 1 \
        else np.zeros((len(robot), 0))
    shared = feats[:, [col[c] for c in ("plate_left_x", "plate_left_y", "plate_right_x", "plate_right_y", "goal_x",
                                        "goal_y", "door_open")]]
    return np.concatenate([((2 * robot + 1) / (2 * n))[:, None], xy, mates, shared], axis=1)


def pressure_plate_dataset(data: str | Path, max_rows: int | None = None) -> PolicyDataset:
    """The E.3 expert's target choices in ``data/demos.npz`` (``wtfg demos pressure-plate``; see the module
    docstring)."""
    path, d = load_demos(data, "pressure-plate", ("episode", "step", "robot", "label", "features", "gradients",
                                             "available"))
    label, available = d["label"].astype(int), d["available"].astype(bool)
    p = available.shape[1]
    if d["gradients"].shape[1:] != (p, 2) or label.min(initial=0) < 0 or label.max(initial=0) >= p:
        raise ValueError(f"{path}: expected gradients (M, {p}, 2) and labels in [0, {p}), got {d['gradients'].shape} "
                         f"and labels in [{label.min()}, {label.max()}]")
    raw = pressure_plate_raw(d)
    chosen_available = available[np.arange(len(label)), label]
    keep = select_rows(chosen_available, max_rows, path, "row whose labelled goal is available")
    return selector_dataset(d["features"][keep], label[keep], d["gradients"][keep], available[keep], raw[keep])
