"""Independent references for the Laplace evidence: closed forms and brute-force integration.

* :func:`linear_regression_log_evidence` — Bayesian linear regression ``a = W x + ε``,
  ``W ~ N(0, α⁻¹ I)``, ``ε ~ N(0, σ² I)``: each output column is ``N(0, σ² I + XXᵀ/α)``,
  evaluated directly as a multivariate normal (no Laplace, no Hessian).
* :func:`linear_regression_optimal_precision` — the ``α`` maximising it (bounded 1-D search).
* :func:`log_evidence_by_quadrature` — ``log ∫ P(D|θ) N(θ; θ₀, α⁻¹ I) dθ`` on a grid, for a
  class with ``d ≤ 2``: the truth against which the Laplace approximation is judged where it is
  not exact (categorical likelihoods, small datasets).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import minimize_scalar
from torch.func import vmap
from wtfg.evidence.classes import PolicyClass
from wtfg.evidence.dataset import PolicyDataset
from wtfg.evidence.likelihoods import log_likelihood, misfit, n_targets


def linear_regression_log_evidence(features: torch.Tensor, targets: torch.Tensor, alpha: float,
                                   noise: float) -> float:
    """``log p(A | X, α, σ)`` for ``features`` ``(N, F)`` and ``targets`` ``(N, K)`` (columns independent)."""
    x = torch.as_tensor(features, dtype=torch.float64)
    y = torch.as_tensor(targets, dtype=torch.float64)
    cov = noise**2 * torch.eye(len(x), dtype=torch.float64) + x @ x.T / alpha
    dist = torch.distributions.MultivariateNormal(torch.zeros(len(x), dtype=torch.float64), covariance_matrix=cov)
    return float(dist.log_prob(y.T).sum())


def linear_regression_optimal_precision(features: torch.Tensor, targets: torch.Tensor, noise: float,
                                        bounds: tuple[float, float] = (1e-6, 1e6)) -> float:
    """``argmax_α`` of :func:`linear_regression_log_evidence` (bounded search over ``log α``)."""
    res = minimize_scalar(lambda la: -linear_regression_log_evidence(features, targets, math.exp(la), noise),
                          bounds=(math.log(bounds[0]), math.log(bounds[1])), method="bounded",
                          options={"xatol": 1e-10})
    return float(math.exp(res.x))


def laplace_against_quadrature(policy: PolicyClass, datasets, prior_precision: float,
                               noise: float | None = None, structure: str = "exact") -> list[dict]:
    """Laplace and quadrature log evidence of ``policy`` (``d ≤ 2``) at fixed hyperparameters, one row per dataset.

    Rows: ``{"n", "laplace", "quadrature", "error"}`` (``error = laplace - quadrature``).
    """
    from wtfg.evidence.laplace import LaplaceConfig, fit_laplace

    cfg = LaplaceConfig(structure=structure, prior_precision=prior_precision, noise=noise or 1.0,
                        optimize_prior=False, optimize_noise=False)
    rows = []
    for data in datasets:
        laplace = fit_laplace(policy, data, cfg).report.log_evidence
        quad = log_evidence_by_quadrature(policy, data, prior_precision, noise=noise)
        rows.append({"n": len(data), "laplace": laplace, "quadrature": quad, "error": laplace - quad})
    return rows


def log_evidence_by_quadrature(policy: PolicyClass, data: PolicyDataset, prior_precision: float,
                               noise: float | None = None, half_width: float = 8.0, points: int = 2001) -> float:
    """``log P(D|M)`` by a trapezoid rule over ``θ₀ ± half_width/√α`` in each of ``d ≤ 2`` dimensions."""
    layout = policy.layout(data)
    d = layout.dim
    if d > 2:
        raise ValueError(f"quadrature is for classes with d <= 2 parameters; {policy.name} has {d}")
    if d == 2:
        points = min(points, 401)
    mean = policy.prior_mean(layout)
    axes = [np.linspace(float(m) - half_width / math.sqrt(prior_precision),
                        float(m) + half_width / math.sqrt(prior_precision), points) for m in mean]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    m = n_targets(policy.likelihood, data)

    def log_joint(theta):
        ell = log_likelihood(policy.likelihood, misfit(policy.likelihood, policy.predict(theta, data), data), m, noise)
        return ell + 0.5 * d * math.log(prior_precision / (2 * math.pi)) \
            - 0.5 * prior_precision * ((theta - mean) ** 2).sum()

    thetas = torch.as_tensor(grid, dtype=torch.float64)
    with torch.no_grad():
        values = torch.cat([vmap(log_joint)(chunk) for chunk in thetas.split(4096)])
    logf = values.numpy().reshape([points] * d)
    weights = [np.full(points, ax[1] - ax[0]) for ax in axes]
    for w in weights:
        w[0] *= 0.5
        w[-1] *= 0.5
    log_w = sum(np.log(w).reshape([points if i == j else 1 for j in range(d)]) for i, w in enumerate(weights))
    z = logf + log_w
    top = z.max()
    return float(top + math.log(np.exp(z - top).sum()))
