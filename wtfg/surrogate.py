"""The differentiable torch twin of one estimator update.

The twin is an EKF-form step built from the *same* process model and interconnection residuals
as the GTSAM factors, linearised at the GTSAM estimate ``x̂``:

.. math::

    μ^- = f(μ_{t-1}, u), \\quad P^- = F P F^T + Q, \\quad
    r_j = h_j(x̂, v_j) + H_j (μ^- - x̂), \\quad
    K = P^- H^T (H P^- H^T + R)^{-1}, \\quad
    μ^+ = μ^- - K r, \\quad P^+ = P^- - K H P^-,

with ``R`` the folded noise of each factor, all Jacobians taken at ``x̂`` (the GTSAM factor
folds its noise at ``μ⁻``, the only point known before the update; the two coincide for linear
factors). On a linear-Gaussian graph this is the Kalman filter
and agrees with GTSAM to round-off; in general it gives the local sensitivities
``∂x_i'/∂x_k`` (through ``v_j`` and ``R``) and ``∂x_i'/∂a`` (through ``f``) that the gradient
paths chain together.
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
        values: ``(1, n_k)`` input values (differentiable; ``values[slot]`` is ignored).
        covs: ``(n_k, n_k)`` input covariances (``None`` for exact inputs such as actions).
    """

    interconnection: Interconnection
    slot: int
    values: tuple[torch.Tensor, ...]
    covs: tuple[torch.Tensor | None, ...]


def twin_update(
    spec: RecursiveEstimator,
    prior: Belief,
    controls: Sequence[torch.Tensor],
    factors: Sequence[TwinFactor],
    linearization: torch.Tensor,
) -> Belief:
    """One differentiable estimator update.

    Args:
        spec: the estimator.
        prior: belief after the previous step (a constant).
        controls: ``(c_k,)`` actions driving the process model (differentiable).
        factors: the available interconnections' evidence.
        linearization: ``(n,)`` the GTSAM estimate of the new state (a constant).

    Returns:
        the updated belief; its mean and covariance carry the autograd graph.
    """
    x_prev = prior.mean.unsqueeze(0)
    u = [c.reshape(1, -1) for c in controls]
    mean_pred = spec.process.predict(x_prev, *u)[0]
    F = spec.process.jacobians(x_prev, *u)[0][0]
    Q = spec.process.noise(x_prev, *u)
    cov_pred = F @ prior.cov @ F.T + (spec.Q if Q is None else Q)
    if not factors:
        return Belief(mean_pred, cov_pred)
    x_hat = linearization.detach().unsqueeze(0)
    Hs, rs, Rs = [], [], []
    for f in factors:
        ic = f.interconnection
        at_hat = list(f.values)
        at_hat[f.slot] = x_hat
        res, jac = ic.linearize(*at_hat)
        H = jac[f.slot][0]
        Hs.append(H)
        rs.append(res[0] + H @ (mean_pred - x_hat[0]))
        Rs.append(folded_noise(ic, f.slot, at_hat, f.covs, jac))
    if len(factors) == 1:
        H, r, R = Hs[0], rs[0], Rs[0]
    else:
        H, r, R = torch.cat(Hs, 0), torch.cat(rs, 0), torch.block_diag(*Rs)
    HP = H @ cov_pred
    S = HP @ H.T + R
    K = torch.linalg.solve(S, HP).T  # P⁻Hᵀ S⁻¹ (S symmetric)
    mean = mean_pred - K @ r
    cov = cov_pred - K @ HP  # P⁻ - P⁻Hᵀ S⁻¹ H P⁻
    return Belief(mean, 0.5 * (cov + cov.T))
