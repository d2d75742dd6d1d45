"""Switched coupling: a quantity follows another while a likelihood says they are attached."""

from __future__ import annotations

import torch

from wtfg.belief import as_tensor
from wtfg.interconnection import Interconnection

_FOLLOWER = object()  # default ``updates``: the follower only


class SwitchedCoupling(Interconnection):
    """``h = x_follower - x_leader - offset`` with noise ``R / max(p, floor)``.

    ``p`` is the first component of the ``likelihood`` input (an estimate of a probability in
    ``[0, 1]``). In the handover an object held by a gripper follows it when the grasp is
    likely (``p → 1``: noise ``R``) and is decoupled otherwise (``p → 0``: noise ``R / floor``,
    i.e. almost no information). ``p`` acts through the noise only, so ``∂h/∂likelihood = 0``;
    ``∂h/∂x_follower = I``, ``∂h/∂x_leader = -I``. :meth:`noise_cov` is differentiable in ``p``
    (for ``p > floor``).

    Args:
        name: interconnection name.
        follower: estimator that is coupled (e.g. the object position) ``(B, n)``.
        leader: estimator (or sensor) it follows (e.g. the end-effector position) ``(B, n)``.
        likelihood: estimator of the coupling probability ``(B, k)`` (``k ≥ 1``, first component used).
        dim: the coupled dimension ``n`` (may be implied by ``offset`` or a non-scalar ``noise``).
        offset: constant ``(n,)`` offset of the follower from the leader (default zero).
        noise: ``R``, the coupling's covariance when certainly attached (``(n, n)``, ``(n,)``
            variances or a scalar variance; default ``1e-4``). Must be positive definite.
        floor: lower bound on ``p`` so the noise stays finite when decoupled.
        updates: default ``(follower,)``; pass ``None`` (every estimator) or a tuple to override.
        robust: as :class:`wtfg.interconnection.Interconnection`.

    Residual dimension ``n``: ``dim=``, else the size of ``offset``, else that of a non-scalar ``noise``.
    Input order: ``(follower, leader, likelihood)``.
    """

    def __init__(self, name: str, follower: str, leader: str, likelihood: str, *, offset=None,
                 dim: int | None = None, noise=1e-4, floor: float = 1e-3, updates=_FOLLOWER, **kw):
        off = None if offset is None else as_tensor(offset, name=f"'{name}' offset").reshape(-1)
        if dim is None and off is not None:
            dim = off.numel()
        if dim is None and noise is not None and as_tensor(noise).ndim > 0:
            dim = as_tensor(noise).shape[0]
        if dim is None:
            raise ValueError(f"'{name}': give dim= (the coupled dimension), an offset= or a matrix/vector noise=")
        if off is not None and off.numel() != dim:
            raise ValueError(f"'{name}': offset has {off.numel()} components, dim is {dim}")
        if not 0 < floor <= 1:
            raise ValueError(f"'{name}': floor must lie in (0, 1], got {floor}")
        super().__init__(name, (follower, leader, likelihood), dim, noise=noise,
                         updates=(follower,) if updates is _FOLLOWER else updates, **kw)
        if torch.linalg.eigvalsh(self._noise).min() <= 0:
            raise ValueError(f"'{name}': noise must be positive definite (it is scaled by 1/p)")
        self.offset = off
        self.floor = float(floor)

    def _check(self, f, l, p):
        if f.shape != l.shape or f.ndim != 2 or f.shape[1] != self.dim:
            raise ValueError(
                f"'{self.name}': follower {tuple(f.shape)} and leader {tuple(l.shape)} must both be (B, {self.dim})"
            )
        if p.ndim != 2 or p.shape[1] < 1:
            raise ValueError(f"'{self.name}': likelihood must be (B, k >= 1), got {tuple(p.shape)}")

    def residual(self, f, l, p):
        self._check(f, l, p)
        h = f - l
        return h if self.offset is None else h - self.offset.to(h.dtype)

    def jacobians(self, f, l, p):
        self._check(f, l, p)
        B, n = f.shape
        eye = torch.eye(n, dtype=f.dtype).expand(B, n, n)
        return eye, -eye, torch.zeros(B, n, p.shape[1], dtype=f.dtype)

    def noise_cov(self, f, l, p):
        """``(B, n, n)``: ``R / max(p, floor)`` per row."""
        self._check(f, l, p)
        scale = 1.0 / torch.clamp_min(p[:, 0], self.floor)
        return scale[:, None, None] * self._noise.to(p.dtype)
