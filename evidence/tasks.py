"""Evidence next to the task runs (``wtfg evidence TASK --data DIR``): task recordings as :class:`PolicyDataset`.

A reader turns what a task's ``wtfg demos`` command wrote (``DIR/demos.npz``) into decisions to
explain. Every reader gives the selector form — a categorical choice among the gradient paths of
one robot (or arm) at one step — and, alike for the three tasks:

* the gradients are divided by one constant, the median norm of the available ones, so that the
  structure-only sharpness ``β`` is of order one (the selector classes read gradients only through
  ``β‖∇^p‖``, and with the evidence-optimal prior precision the evidence does not depend on that
  constant; without it the hyperparameter search starts 10⁵–10⁸ away from its optimum);
* the context and the raw observation are standardised column by column (zero mean, unit
  standard deviation over the rows kept; constant columns become zero), so that one prior
  precision per group suits every input.

The tasks:

* ``search`` (``wtfg demos search``): one row per step where the TSP expert labels a target goal
  for the ground robot; the choice is that goal's index, the gradients the target goals' ``∇_a g_k``
  (first two components), available where the goal is; the task context the robots' position
  estimates and the sensor-noise scalar; the raw observation the occupancy map estimate and both
  positions (what an end-to-end policy would read).
* ``pressure-plate`` (``wtfg demos pressure-plate``): one row per step and ground robot; the choice
  is the E.3 expert's target among the robot's four goals (plate left, plate right, door, goal),
  the gradients those goals' ``∇_a g_k`` ``(4, 2)``, available where the goal is. Rows whose
  labelled goal is unavailable (the expert may assign a plate the quadrotor has not mapped yet) are
  dropped: no path-selecting class can explain them. The task context is the robot's KNN features
  (:data:`wtfg.tasks.pressure_plate.knn.FEATURES`: own position, plates, goal, door flag, teammate
  fraction and plate margins); the raw observation what an end-to-end policy reads instead: the
  robot's identifier ``(2r+1)/(2N)``, its position, its teammates' positions (in robot order),
  the plates, the goal and the door flag — the positions without the engineered margins.
* ``handover`` (``wtfg demos handover``): one row per step and arm where the expert moved the arm
  and the seven candidates explain its direction (soft label summing to one); the choice is the
  **argmax of the NNLS soft label** (the categorical likelihood takes hard choices; the LD selector
  trains by cross-entropy on the soft label itself, so the hard choice discards the label's
  spread); the gradients ``(7, 3)`` are the gated real path gradients ``∇^p`` for the reach,
  carry and avoid candidates and zero for the four nullspace directions (the directional
  derivative of the steepest cost along them is zero by construction, so AICON's steepest rule
  never picks them), available where the candidate is valid. The task context is what the LD
  selector reads (:func:`wtfg.tasks.handover.learned.demo_arrays`): the candidate features
  (directions, validity mask, real gradient norms) and the graph-state context; the raw
  observation the graph-state context vector alone (end-effectors, object, grasp, reach, obstacle
  distance and proximity, arm id: the state an end-to-end policy reads, without the gradients).

:func:`task_evidence` compares the standard classes (structure-only, world/task and its
mismatched variants, end-to-end) in their selector form, writes the table (JSON + Markdown) and
the evidence against dataset size (JSON, Markdown, PNG).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from wtfg.evidence.dataset import PolicyDataset


def _load(data: str | Path, task: str, fields: tuple[str, ...]) -> tuple[Path, dict[str, np.ndarray]]:
    """The arrays of ``data/demos.npz``; clear errors for a missing file or a file of another task."""
    path = Path(data) / "demos.npz"
    if not path.is_file():
        raise FileNotFoundError(f"no {path}: record demonstrations first with `wtfg demos {task} --out {data}`")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    missing = [k for k in fields if k not in arrays]
    if missing:
        raise ValueError(f"{path} lacks {missing}: not a `wtfg demos {task}` recording (or an older one); "
                         f"record it again with `wtfg demos {task} --out {data}`")
    return path, arrays


def _rows(keep: np.ndarray, max_rows: int | None, path: Path, what: str) -> np.ndarray:
    keep = np.flatnonzero(keep)
    if max_rows is not None:
        keep = keep[:max_rows]
    if len(keep) == 0:
        raise ValueError(f"{path}: no {what}; record more (or longer) episodes")
    return keep


def standardise(x: np.ndarray) -> np.ndarray:
    """Columns of ``x`` ``(N, F)`` shifted to zero mean and scaled to unit standard deviation (constant ones to 0)."""
    x = np.asarray(x, dtype=float)
    std = x.std(axis=0)
    return (x - x.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)


def unit_median_norm(gradients: np.ndarray, available: np.ndarray) -> np.ndarray:
    """``gradients`` ``(N, P, A)`` divided by the median norm of the available nonzero ones (unchanged if none)."""
    norms = np.linalg.norm(gradients, axis=2)[available]
    norms = norms[norms > 0]
    return gradients / np.median(norms) if len(norms) else gradients


def _dataset(context, choices, gradients, available, raw) -> PolicyDataset:
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    available = np.asarray(available, dtype=bool)
    return PolicyDataset(context=t(standardise(context)),
                         choices=torch.as_tensor(np.asarray(choices), dtype=torch.int64),
                         gradients=t(unit_median_norm(np.asarray(gradients, dtype=float), available)),
                         available=torch.as_tensor(available), raw=t(standardise(raw)))


def search_dataset(data: str | Path, max_rows: int | None = None) -> PolicyDataset:
    """The search expert's labelled decisions in ``data/demos.npz`` (``wtfg demos search``; see the module
    docstring)."""
    path, d = _load(data, "search", ("ground_label", "gradients", "available", "ground", "drone", "sensor_noise",
                                     "occupancy"))
    keep = _rows(d["ground_label"] >= 0, max_rows, path, "step has a ground-robot label")
    context = np.concatenate([d["ground"][keep], d["drone"][keep], d["sensor_noise"][keep, None]], axis=1)
    raw = np.concatenate([d["occupancy"][keep], d["ground"][keep], d["drone"][keep]], axis=1)
    return _dataset(context, d["ground_label"][keep], d["gradients"][keep], d["available"][keep], raw)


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
    path, d = _load(data, "pressure-plate", ("episode", "step", "robot", "label", "features", "gradients",
                                             "available"))
    label, available = d["label"].astype(int), d["available"].astype(bool)
    p = available.shape[1]
    if d["gradients"].shape[1:] != (p, 2) or label.min(initial=0) < 0 or label.max(initial=0) >= p:
        raise ValueError(f"{path}: expected gradients (M, {p}, 2) and labels in [0, {p}), got {d['gradients'].shape} "
                         f"and labels in [{label.min()}, {label.max()}]")
    raw = pressure_plate_raw(d)
    chosen_available = available[np.arange(len(label)), label]
    keep = _rows(chosen_available, max_rows, path, "row whose labelled goal is available")
    return _dataset(d["features"][keep], label[keep], d["gradients"][keep], available[keep], raw[keep])


def handover_dataset(data: str | Path, max_rows: int | None = None) -> PolicyDataset:
    """The handover expert's candidate choices in ``data/demos.npz`` (``wtfg demos handover``; see the module
    docstring: the choice is the argmax of the soft label)."""
    path, d = _load(data, "handover", ("directions", "valid", "features", "context", "label"))
    label, valid, directions = d["label"], d["valid"].astype(bool), d["directions"]
    n_real = 3
    if directions.ndim != 3 or directions.shape[2] != 3 or not label.shape == valid.shape == directions.shape[:2]:
        raise ValueError(f"{path}: expected directions (M, 7, 3) with valid and label (M, 7), got "
                         f"{directions.shape}, {valid.shape}, {label.shape}")
    keep = _rows((label.sum(axis=1) > 0.5) & valid.any(axis=1), max_rows, path,
                 "row whose demonstrated direction the candidates explain (soft label summing to one)")
    choices = np.where(valid, label, -1.0).argmax(axis=1)
    norms = d["features"][:, -n_real:]  # Candidates.features() ends with the real paths' gated gradient norms
    magnitude = np.concatenate([norms, np.zeros((len(norms), directions.shape[1] - n_real))], axis=1)
    gradients = -directions * magnitude[:, :, None]  # directions are the unit descent directions -∇/‖∇‖
    context = np.concatenate([d["features"], d["context"]], axis=1)
    return _dataset(context[keep], choices[keep], gradients[keep], valid[keep], d["context"][keep])


READERS = {"search": search_dataset, "pressure-plate": pressure_plate_dataset, "handover": handover_dataset}


def task_evidence(task: str, data, out, *, sizes=None, max_rows: int | None = None) -> dict:
    """Evidence of the standard classes on a task's recordings; writes tables and a plot into ``out``."""
    from matplotlib.figure import Figure
    from wtfg.evidence.plots import plot_evidence_curve
    from wtfg.evidence.study import evidence_curve, standard_classes

    if task not in READERS:
        raise ValueError(f"no evidence reader for task {task!r}; tasks with one: {', '.join(sorted(READERS))}")
    dataset = READERS[task](data, max_rows)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = len(dataset)
    sizes = sorted({s for s in (sizes or (10, 30, 100, 300, 1000)) if s < n} | {n})
    curve = evidence_curve(standard_classes("selector"), dataset, sizes)
    table = curve.tables[-1]  # the curve ends at all n rows: its last table is the full comparison
    table.write(out)
    curve.write(out)
    fig = Figure(figsize=(5.5, 3.6))
    plot_evidence_curve(curve, ax=fig.add_subplot())
    fig.tight_layout()
    fig.savefig(out / "evidence_curve.png", dpi=130)
    return {"rows": n, "table": table, "curve": curve, "ranking": table.ranking()}
