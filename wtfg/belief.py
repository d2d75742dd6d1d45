"""Beliefs: what a recursive estimator reports after each update."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

DTYPE = torch.float64
"""The dtype of every estimate in wtfg (GTSAM works in double precision)."""


def as_tensor(value, *, name: str = "value") -> torch.Tensor:
    """Convert an array-like to a float64 tensor (no copy when it already is one)."""
    if isinstance(value, torch.Tensor):
        return value.to(DTYPE)
    try:
        return torch.as_tensor(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name}: expected numbers or an array, got {type(value).__name__}") from err


@dataclass(frozen=True)
class Belief:
    """A Gaussian belief over one world quantity.

    Attributes:
        mean: ``(n,)`` the estimate.
        cov: ``(n, n)`` its marginal covariance.
    """

    mean: torch.Tensor
    cov: torch.Tensor

    @classmethod
    def of(cls, mean, cov) -> Belief:
        """Build a belief from array-likes, checking the shapes agree."""
        m = as_tensor(mean, name="mean").reshape(-1)
        c = as_tensor(cov, name="cov")
        if c.ndim == 1:
            c = torch.diag(c)
        if c.shape != (m.numel(), m.numel()):
            raise ValueError(
                f"belief covariance has shape {tuple(c.shape)}, expected {(m.numel(), m.numel())} "
                "for a mean of that size"
            )
        return cls(m, c)

    @property
    def dim(self) -> int:
        return self.mean.numel()

    @property
    def std(self) -> torch.Tensor:
        """``(n,)`` marginal standard deviations."""
        return torch.sqrt(torch.diagonal(self.cov).clamp_min(0.0))

    def detach(self) -> Belief:
        return Belief(self.mean.detach(), self.cov.detach())

    def numpy(self) -> tuple[np.ndarray, np.ndarray]:
        return self.mean.detach().numpy().copy(), self.cov.detach().numpy().copy()

    def __repr__(self) -> str:
        m = np.array2string(self.mean.detach().numpy(), precision=4, suppress_small=True)
        s = np.array2string(self.std.detach().numpy(), precision=4, suppress_small=True)
        return f"Belief(mean={m}, std={s})"
