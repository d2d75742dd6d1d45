"""Likelihoods from distances: is a distance below (or above) a threshold?"""

from __future__ import annotations

import torch

from wtfg.interconnection import Interconnection

_LIKELIHOOD = object()  # default ``updates``: the likelihood only


class LikelihoodFromDistance(Interconnection):
    """``h = p - σ(s (threshold - d) / scale)``: the likelihood that a distance is below a threshold.

    ``σ`` is the logistic function and ``s = +1`` for ``direction="below"`` (in reach, near an
    obstacle) or ``s = -1`` for ``"above"``; so ``p = 0.5`` at ``d = threshold`` and ``scale``
    sets how sharp the transition is. With ``u = s (threshold - d)/scale``:
    ``∂h/∂p = 1``, ``∂h/∂d = s σ(u)(1 - σ(u)) / scale``.

    Args:
        name: interconnection name.
        likelihood: estimator of the probability ``p`` ``(B, 1)``.
        distance: estimator or sensor of the distance ``d`` ``(B, 1)``.
        scale: positive length scale of the transition.
        threshold: the distance at which ``p = 0.5``.
        direction: ``"below"`` (``p → 1`` as ``d → 0``) or ``"above"``.
        updates: default ``(likelihood,)``: the likelihood is derived from the distance and does
            not feed it back; pass ``None`` (every estimator) or a tuple to override.
        noise, robust: as :class:`wtfg.interconnection.Interconnection`.

    Residual dimension 1. Input order: ``(likelihood, distance)``.
    """

    def __init__(self, name: str, likelihood: str, distance: str, *, scale: float, threshold: float,
                 direction: str = "below", updates=_LIKELIHOOD, **kw):
        if direction not in ("below", "above"):
            raise ValueError(f"'{name}': direction must be 'below' or 'above', got {direction!r}")
        if not scale > 0:
            raise ValueError(f"'{name}': scale must be positive, got {scale}")
        super().__init__(name, (likelihood, distance), 1,
                         updates=(likelihood,) if updates is _LIKELIHOOD else updates, **kw)
        self.scale = float(scale)
        self.threshold = float(threshold)
        self.direction = direction
        self._sign = 1.0 if direction == "below" else -1.0

    def _sigma(self, p, d):
        for what, v in (("likelihood", p), ("distance", d)):
            if v.ndim != 2 or v.shape[1] != 1:
                raise ValueError(f"'{self.name}': {what} must be (B, 1), got {tuple(v.shape)}")
        return torch.sigmoid(self._sign * (self.threshold - d) / self.scale)

    def probability(self, d: torch.Tensor) -> torch.Tensor:
        """``(B, 1)``: the likelihood the distance ``d`` ``(B, 1)`` implies."""
        return self._sigma(torch.zeros_like(d), d)

    def residual(self, p, d):
        return p - self._sigma(p, d)

    def jacobians(self, p, d):
        sg = self._sigma(p, d)
        return torch.ones_like(p).unsqueeze(2), (self._sign / self.scale * sg * (1 - sg)).unsqueeze(2)
