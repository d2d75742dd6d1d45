"""The handover's evidence reader (``wtfg evidence handover``).

``handover`` (``wtfg demos handover``): one row per step and arm where the expert moved the arm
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
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from wtfg.evidence.dataset import PolicyDataset
from wtfg.evidence.tasks import load_demos, select_rows, selector_dataset


def handover_dataset(data: str | Path, max_rows: int | None = None) -> PolicyDataset:
    """The handover expert's candidate choices in ``data/demos.npz`` (``wtfg demos handover``; see the module
    docstring: the choice is the argmax of the soft label)."""
    path, d = load_demos(data, "handover", ("directions", "valid", "features", "context", "label"))
    label, valid, directions = d["label"], d["valid"].astype(bool), d["directions"]
    n_real = 3
    if directions.ndim != 3 or directions.shape[2] != 3 or not label.shape == valid.shape == directions.shape[:2]:
        raise ValueError(f"{path}: expected directions (M, 7, 3) with valid and label (M, 7), got "
                         f"{directions.shape}, {valid.shape}, {label.shape}")
    keep = select_rows((label.sum(axis=1) > 0.5) & valid.any(axis=1), max_rows, path,
                 "row whose demonstrated direction the candidates explain (soft label summing to one)")
    choices = np.where(valid, label, -1.0).argmax(axis=1)
    norms = d["features"][:, -n_real:]  # Candidates.features() ends with the real paths' gated gradient norms
    magnitude = np.concatenate([norms, np.zeros((len(norms), directions.shape[1] - n_real))], axis=1)
    gradients = -directions * magnitude[:, :, None]  # directions are the unit descent directions -∇/‖∇‖
    context = np.concatenate([d["features"], d["context"]], axis=1)
    return selector_dataset(context[keep], choices[keep], gradients[keep], valid[keep], d["context"][keep])
