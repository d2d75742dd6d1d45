r"""The differentiable torch twin of one estimator update.

The twin is the update GTSAM performs, written in torch from the *same* process model and
interconnection residuals as the GTSAM factors. GTSAM's incremental smoother inserts the new
state at the predicted mean ``μ⁻`` and takes one Gauss–Newton step with every factor linearised
there; in EKF form that step is

.. math::

    μ^- = f(μ_{t-1}, u), \quad P^- = F P F^T + Q, \quad
    r_j = h_j(μ^-, v_j), \quad H_j = ∂h_j/∂x\,(μ^-, v_j), \quad
    K = P^- H^T (H P^- H^T + R)^{-1}, \quad
    μ^+ = μ^- - K r, \quad P^+ = P^- - K H P^-,

with ``R`` each factor's noise with the other inputs' uncertainty folded in at ``μ⁻`` (as the
GTSAM factor folds it). The linearisation point ``μ⁻`` is itself a function of the action and
of the inputs, and the twin keeps that dependence (``H``, ``R`` and ``K`` are differentiated
too), so its mean and covariance are GTSAM's and their derivatives are the exact derivatives of
GTSAM's reported estimate w.r.t. the action ``u`` and every input ``v_j`` — what the gradient
paths chain together. On a linear-Gaussian graph this is the Kalman filter.

**Where it is not GTSAM's.** GTSAM's smoother keeps the last ``lag`` states and, at the next
update, relinearises an earlier state whose estimate moved by more than its threshold (0.1);
that re-solves the window jointly. The twin differentiates the filter step from the previous
reported belief, which is what the smoother computes whenever no earlier state is relinearised
(always for a filter, ``lag=None``, and for linear factors, where relinearising changes
nothing); after a relinearisation the paths are the derivative of the filter step and differ
from the smoother's by that re-solve (below 1e-6 relative on the task graphs, larger while an
estimate is still moving far; measured in ``benchmarks/bench_gradients.py``). Whatever reads an
estimate downstream (a later estimator's update, a goal) reads it at GTSAM's reported belief,
with the twin's derivative (:func:`wtfg.paths._at`).

**One linearisation.** In a step with gradients, :meth:`wtfg.AiconGraph.step` builds the twin
inside each estimator's update: :func:`predict` and :func:`linearize` run once, with autograd,
and their detached values are GTSAM's first Gauss–Newton linearisation and the innovation gate's
input; :func:`correct` then gives the twin. :func:`twin_update` composes the three for a replay.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from wtfg.belief import Belief
from wtfg.components import RecursiveEstimator
from wtfg.interconnection import Interconnection, folded_noise


@dataclass(frozen=True)
class TwinFactor:
    """One interconnection's evidence for the twin of one estimator update.

    Attributes:
        interconnection: the AI.
        slot: index of the updated estimator among the AI's inputs.
        values: ``(1, n_k)`` input values, or ``(B, n_k)`` for ``B`` copies (differentiable;
            ``values[slot]`` is ignored).
        covs: ``(n_k, n_k)`` (or ``(B, n_k, n_k)``) input covariances (``None`` for exact inputs
            such as actions).
    """

    interconnection: Interconnection
    slot: int
    values: tuple[torch.Tensor, ...]
    covs: tuple[torch.Tensor | None, ...]


def action_leaves(u: dict[str, torch.Tensor], names) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """``(actions, leaves)``: ``u`` with the actions ``names`` (those driving one update) replaced by
    autograd leaves of their values, and those leaves — where a twin's path gradients start."""
    leaves = {a: u[a].detach().requires_grad_(True) for a in names}
    return {**u, **leaves}, leaves


def predict(spec: RecursiveEstimator, prior: Belief, controls: Sequence[torch.Tensor], *, cov: bool = True,
            jacobian: bool = False):
    """The process step ``μ⁻ = f(μ, u)``, ``P⁻ = F P Fᵀ + Q`` (``P⁻`` is ``None`` unless ``cov``).
    ``jacobian`` (with ``cov``): also ``F``, a third item.

    Differentiable in ``controls``; the one prediction GTSAM's estimator starts from, its innovation
    gate reads and the twin updates from.

    One copy: ``prior`` mean ``(n,)``, cov ``(n, n)``, controls ``(c_k,)``; returns ``(n,)``, ``(n, n)``.
    ``B`` copies (:mod:`wtfg.batched`): mean ``(B, n)``, cov ``(B, n, n)``, controls ``(B, c_k)``;
    returns ``(B, n)``, ``(B, n, n)``, each copy's step the one-copy formula on its own row (a
    process noise that depends on the state or the controls is evaluated copy by copy unless the
    model returns it batched, ``(B, n, n)``).
    """
    batched = prior.mean.ndim == 2
    x_prev = prior.mean if batched else prior.mean.unsqueeze(0)
    u = list(controls) if batched else [c.reshape(1, -1) for c in controls]
    mean_pred = spec.process.predict(x_prev, *u)
    if not batched:
        mean_pred = mean_pred[0]
    if not cov:
        return mean_pred, None
    F = spec.process.jacobians(x_prev, *u)[0]
    Q = spec.process.noise(x_prev, *u)
    if Q is None:
        Q = spec.Q
    elif batched and Q.ndim == 2 and x_prev.shape[0] > 1:  # a one-copy noise model: copy by copy
        Q = torch.stack([spec.process.noise(x_prev[b:b + 1], *(c[b:b + 1] for c in u))
                         for b in range(x_prev.shape[0])])
    F = F if batched else F[0]
    cov_pred = F @ prior.cov @ F.mT + Q
    return (mean_pred, cov_pred, F) if jacobian else (mean_pred, cov_pred)


def linearize(factor: TwinFactor, x_lin: torch.Tensor, *, batched: bool = False, every_input: bool = False):
    """One factor linearised with the updated state at ``x_lin``: ``(r, H, R)``.

    ``R`` is the factor's noise with the other inputs' uncertainty folded in there. This one
    linearisation serves GTSAM's first Gauss–Newton iteration, the innovation gate and the twin.

    One copy: ``x_lin`` ``(1, n)``; returns ``r (m,)``, ``H (m, n)``, ``R (m, m)``. With ``batched``
    (``B`` copies, the factor's values ``(B, n_k)``): ``x_lin`` ``(B, n)``; returns ``(B, m)``,
    ``(B, m, n)``, ``(B, m, m)`` — the factor API is batched, so this is the same call.
    ``every_input`` (one copy): also the ``(m, n_k)`` Jacobian w.r.t. every input, a fourth item.
    """
    ic = factor.interconnection
    at = list(factor.values)
    at[factor.slot] = x_lin
    res, jac = ic.linearize(*at)
    R = folded_noise(ic, factor.slot, at, factor.covs, jac, batched=batched)
    if batched:
        return res, jac[factor.slot], R
    if every_input:
        return res[0], jac[factor.slot][0], R, [J[0] for J in jac]
    return res[0], jac[factor.slot][0], R


def _block_diag(blocks: Sequence[torch.Tensor]) -> torch.Tensor:
    """``(B, Σm, Σm)`` block-diagonal matrices from ``(B, m_j, m_j)`` blocks (``torch.block_diag`` per copy)."""
    B = blocks[0].shape[0]
    total = sum(b.shape[-1] for b in blocks)
    rows, start = [], 0
    for b in blocks:
        m = b.shape[-1]
        pad = (start, total - start - m)
        rows.append(torch.cat([b.new_zeros(B, m, pad[0]), b, b.new_zeros(B, m, pad[1])], -1))
        start += m
    return torch.cat(rows, -2)


def correct(mean_pred: torch.Tensor, cov_pred: torch.Tensor, linearized, masks=None) -> Belief:
    """The Gauss–Newton (EKF) step from ``(μ⁻, P⁻)`` with the factors linearised there (:func:`linearize`).

    One copy: ``μ⁻ (n,)``, ``P⁻ (n, n)`` and the factors' ``(r (m,), H (m, n), R (m, m))``. ``B``
    copies: ``μ⁻ (B, n)``, ``P⁻ (B, n, n)``, factors ``((B, m), (B, m, n), (B, m, m))`` and
    ``masks``, one ``(B,)`` bool per factor (or ``None``: all present), False where copy ``b`` has
    no such evidence this step (a missing or gated reading). A masked factor enters copy ``b`` as
    ``r = 0``, ``H = 0``, ``R = I``: its block of ``S = H P⁻ Hᵀ + R`` is ``I`` and uncoupled from
    the others, so its columns of ``K = P⁻ Hᵀ S⁻¹`` vanish and copy ``b``'s step is the step
    without it — the other copies keep theirs.
    """
    if not linearized:
        return Belief(mean_pred, cov_pred)
    batched = mean_pred.ndim == 2
    if batched and masks is not None:
        out = []
        for (r, H, R), ok in zip(linearized, masks):
            if not bool(ok.all()):
                eye = torch.eye(R.shape[-1], dtype=R.dtype)
                r = torch.where(ok[:, None], r, 0.0)
                H = torch.where(ok[:, None, None], H, 0.0)
                R = torch.where(ok[:, None, None], R, eye)
            out.append((r, H, R))
        linearized = out
    if len(linearized) == 1:
        ((r, H, R),) = linearized
    else:
        r = torch.cat([f[0] for f in linearized], -1)
        H = torch.cat([f[1] for f in linearized], -2)
        R = _block_diag([f[2] for f in linearized]) if batched else torch.block_diag(*[f[2] for f in linearized])
    HP = H @ cov_pred
    S = HP @ H.mT + R
    K = torch.linalg.solve(S, HP).mT  # P⁻Hᵀ S⁻¹ (S symmetric)
    mean = mean_pred - ((K @ r.unsqueeze(-1)).squeeze(-1) if batched else K @ r)
    cov = cov_pred - K @ HP  # P⁻ - P⁻Hᵀ S⁻¹ H P⁻
    return Belief(mean, 0.5 * (cov + cov.mT))


def twin_update(
    spec: RecursiveEstimator,
    prior: Belief,
    controls: Sequence[torch.Tensor],
    factors: Sequence[TwinFactor],
) -> Belief:
    """One differentiable estimator update, linearised at the predicted mean (module docstring):
    :func:`predict`, :func:`linearize` of every factor at ``μ⁻``, :func:`correct`.

    Args:
        spec: the estimator.
        prior: belief after the previous step (a constant).
        controls: ``(c_k,)`` actions driving the process model (differentiable).
        factors: the available interconnections' evidence.

    Returns:
        the updated belief; its mean and covariance carry the autograd graph.
    """
    mean_pred, cov_pred = predict(spec, prior, controls)
    x_lin = mean_pred.unsqueeze(0)  # where GTSAM linearises; differentiable, so H, R and K are too
    return correct(mean_pred, cov_pred, [linearize(f, x_lin) for f in factors])
