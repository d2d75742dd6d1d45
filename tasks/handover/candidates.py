"""Candidate directions of the handover (paper appendix B.2) and the soft labels of demonstrations.

Per arm, seven candidate descent directions of its end-effector: the three real gradient paths
(reach, carry, avoid; see :data:`wtfg.tasks.handover.graph.REAL_PATHS`), each as the unit descent
direction ``-∇ᵖ/‖∇ᵖ‖`` of its gated gradient, then the four nullspace directions ``±u₁, ±u₂`` of the
steepest gated gradient (:func:`wtfg.rules.candidate_directions`, which also gives the validity
mask: a real path is invalid when its goal is unavailable or its gated gradient vanishes; the
nullspace set is valid when a steepest path exists).

A demonstrated displacement ``v`` becomes a soft label by non-negative least squares: the mixture
``w ≥ 0`` over the valid candidates ``D`` minimising ``‖Dᵀw - v̂‖``, normalised to sum to one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from wtfg.tasks.handover.graph import REAL_PATHS, name, path_gates

from wtfg.paths import ActionPaths, GradientPath
from wtfg.rules import candidate_directions, steepest

CANDIDATE_NAMES = ("reach", "carry", "avoid", "null_1+", "null_1-", "null_2+", "null_2-")
GRADIENT_TOL = 1e-9
"""Gated gradients smaller than this count as vanished (their candidate is invalid)."""


@dataclass(frozen=True)
class Candidates:
    """The seven candidate directions of one arm at one step.

    Attributes:
        arm: ``"giver"`` or ``"receiver"``.
        directions: ``(7, 3)`` unit descent directions (rows of invalid candidates are zero).
        valid: ``(7,)`` bool mask.
        gains: ``(7,)`` speed scale of each candidate (the gate of a real path, 1 for nullspace ones).
        gradients: ``(3, 3)`` the gated real path gradients.
        steepest: index of the steepest valid real path, or ``None``.
    """

    arm: str
    directions: torch.Tensor
    valid: torch.Tensor
    gains: torch.Tensor
    gradients: torch.Tensor
    steepest: int | None

    def features(self) -> np.ndarray:
        """``(7·3 + 7 + 3,)`` flat features for a selector: directions, mask, real gradient norms."""
        return np.concatenate([self.directions.numpy().ravel(), self.valid.numpy().astype(float),
                               self.gradients.norm(dim=1).numpy()])


def arm_candidates(result, arm: str) -> Candidates:
    """The :class:`Candidates` of ``arm`` from a graph step's ``result`` (needs its gradients)."""
    if result.paths is None:
        raise ValueError("candidate directions need the step's gradient paths: step the graph with gradients=True")
    pg = result.paths
    by_trace = {p.trace: (g, ok) for p, g, ok in zip(pg.paths, pg.gradients, pg.available)}
    gates = path_gates(result.beliefs, arm)
    grads, avail = [], []
    for i, (_, trace) in enumerate(REAL_PATHS[arm]):
        if trace not in by_trace:
            raise KeyError(f"the graph has no gradient path {' → '.join(trace)}: was it built by handover.graph?")
        g, ok = by_trace[trace]
        g = gates[i] * g
        if g.norm() < GRADIENT_TOL:
            g = torch.zeros_like(g)
        grads.append(g)
        avail.append(bool(ok))
    G = torch.stack(grads)
    paths = ActionPaths(name("disp", arm), tuple(GradientPath(t) for _, t in REAL_PATHS[arm]), -G,
                        torch.tensor(avail))
    directions, valid = candidate_directions(paths, n_real=3)
    valid = valid & torch.tensor([True, True, True] + [bool(G.abs().sum() > 0)] * 4)
    gains = torch.cat([gates, torch.ones(4, dtype=torch.float64)])
    best = steepest(paths)
    if best is not None and not bool(valid[best]):  # every available gradient vanished
        best = None
    return Candidates(arm, directions * valid.unsqueeze(1), valid, gains, G, best)


@dataclass(frozen=True)
class SoftLabel:
    """A demonstrated direction explained by the candidates.

    Attributes:
        weights: ``(7,)`` non-negative mixture weights (zero on invalid candidates).
        label: ``(7,)`` the weights normalised to sum to one (all zero when nothing fits).
        residual: ``‖Dᵀw - v̂‖`` for the unit demonstrated direction ``v̂``.
    """

    weights: np.ndarray
    label: np.ndarray
    residual: float


def soft_label(candidates: Candidates, demonstrated: np.ndarray, *, tol: float = 1e-9) -> SoftLabel | None:
    """The NNLS soft label of a demonstrated displacement ``(3,)``; ``None`` when it is (almost) zero."""
    from scipy.optimize import nnls

    v = np.asarray(demonstrated, float).reshape(3)
    n = np.linalg.norm(v)
    if n < tol or not bool(candidates.valid.any()):
        return None
    v = v / n
    idx = np.flatnonzero(candidates.valid.numpy())
    D = candidates.directions.numpy()[idx]  # (k, 3)
    w_valid, res = nnls(D.T, v)
    w = np.zeros(len(CANDIDATE_NAMES))
    w[idx] = w_valid
    s = w.sum()
    return SoftLabel(w, w / s if s > 0 else w, float(res))
