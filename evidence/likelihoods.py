"""The two likelihoods of a policy class: Gaussian for continuous actions, categorical for path choices.

A class maps ``θ`` to per-row outputs ``f`` ``(N, K)``: action means (``K = A``) or path logits
(``K = P``). The negative log-likelihood splits into a data misfit ``L(f)`` and, for the Gaussian,
the noise scale ``σ`` (a hyperparameter, optimised by evidence like the prior precision):

* Gaussian: ``-log p(D|θ) = L/σ² + (M/2) log(2πσ²)``, ``L = ½ Σ_n ‖a_n - f_n‖²``, ``M = N·A``;
* categorical: ``-log p(D|θ) = L = -Σ_n log softmax(f_n)[c_n]``.

So the curvature of the negative log-likelihood is ``s · ∇²L`` with ``s = 1/σ²`` (Gaussian) or
``s = 1``, and the Hessian of ``L`` w.r.t. the outputs is ``Λ_n = I`` or ``diag(p_n) - p_n p_nᵀ``.
"""

from __future__ import annotations

import math

import torch
from wtfg.evidence.dataset import DatasetError, PolicyDataset

GAUSSIAN = "gaussian"
CATEGORICAL = "categorical"
LIKELIHOODS = (GAUSSIAN, CATEGORICAL)
MASKED_LOGIT = -1e4  # an unavailable path's logit: probability exactly 0 in float64, derivatives stay finite


def check_targets(likelihood: str, data: PolicyDataset) -> None:
    """Raise :class:`DatasetError` if ``data`` lacks the targets ``likelihood`` explains."""
    if likelihood == GAUSSIAN and data.actions is None:
        raise DatasetError("a Gaussian (continuous) policy class needs actions (N, A) in the dataset")
    if likelihood == CATEGORICAL and data.choices is None:
        raise DatasetError("a categorical (selector) policy class needs choices (N,) in the dataset")
    if likelihood not in LIKELIHOODS:
        raise ValueError(f"likelihood must be one of {LIKELIHOODS}, got {likelihood!r}")


def mask_logits(logits: torch.Tensor, available: torch.Tensor | None) -> torch.Tensor:
    """Logits ``(N, P)`` with unavailable paths set to a large negative constant."""
    if available is None:
        return logits
    return torch.where(available, logits, torch.full_like(logits, MASKED_LOGIT))


def misfit(likelihood: str, f: torch.Tensor, data: PolicyDataset) -> torch.Tensor:
    """``L``: ``½ Σ‖a - f‖²`` (Gaussian) or ``-Σ log softmax(f)[c]`` (categorical). ``f`` is ``(N, K)``."""
    if likelihood == GAUSSIAN:
        return 0.5 * ((data.actions - f) ** 2).sum()
    return -torch.log_softmax(f, dim=-1).gather(1, data.choices.unsqueeze(1)).sum()


def n_targets(likelihood: str, data: PolicyDataset) -> int:
    """``M``: the number of scalar Gaussian targets (``N·A``), or the number of choices."""
    return data.actions.numel() if likelihood == GAUSSIAN else len(data.choices)


def log_likelihood(likelihood: str, misfit_value, m: int, noise=None):
    """``log p(D|θ)`` from the misfit ``L``; ``noise`` is ``σ`` (Gaussian only; tensor or float)."""
    if likelihood == GAUSSIAN:
        noise = torch.as_tensor(noise, dtype=torch.float64)
        return -misfit_value / noise**2 - 0.5 * m * (math.log(2 * math.pi) + 2 * torch.log(noise))
    return -misfit_value


def output_hessian_root(likelihood: str, f: torch.Tensor) -> torch.Tensor:
    """``R_n`` ``(N, K, K)`` with ``R_n R_nᵀ = Λ_n``, the Hessian of ``L`` w.r.t. the outputs ``f_n``.

    Gaussian: ``R = I``. Categorical: ``R = diag(√p) - p √pᵀ`` (so ``R Rᵀ = diag(p) - p pᵀ``, using ``Σ p = 1``).
    """
    n, k = f.shape
    if likelihood == GAUSSIAN:
        return torch.eye(k, dtype=f.dtype).expand(n, k, k)
    p = torch.softmax(f.detach(), dim=-1)
    root = p.sqrt()
    return torch.diag_embed(root) - p.unsqueeze(2) * root.unsqueeze(1)
