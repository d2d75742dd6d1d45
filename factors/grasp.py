"""Grasp regularities: distance to a grasp point on an object, and the grasp likelihood."""

from __future__ import annotations

import torch

from wtfg.belief import as_tensor
from wtfg.interconnection import Interconnection


class GraspPointDistance(Interconnection):
    """``h = d - ρ(e - o - c)``, ``ρ(v) = sqrt(‖v‖² + ε²)``: distance of an end-effector to a grasp point.

    The grasp point is the object position ``o`` plus a constant offset ``c`` (world frame: the
    object keeps its resting orientation while it is handled, to first order).

    Args:
        name: interconnection name.
        distance: estimator of the distance ``(B, 1)``.
        effector: end-effector position ``(B, 3)``.
        obj: object position ``(B, 3)``.
        offset: ``(3,)`` the grasp point relative to the object.
        eps: smoothing of the norm at zero.
        updates: default ``(distance,)``.

    Residual dimension 1. Input order: ``(distance, effector, obj)``.
    """

    def __init__(self, name: str, distance: str, effector: str, obj: str, *, offset=(0.0, 0.0, 0.0),
                 eps: float = 1e-4, updates=None, **kw):
        super().__init__(name, (distance, effector, obj), 1, updates=(distance,) if updates is None else updates, **kw)
        self.offset = as_tensor(offset, name=f"'{name}' offset").reshape(3)
        self.eps = float(eps)

    def residual(self, d, e, o):
        v = e - o - self.offset.to(e.dtype)
        return d - torch.sqrt((v * v).sum(1, keepdim=True) + self.eps**2)

    def jacobians(self, d, e, o):
        v = e - o - self.offset.to(e.dtype)
        g = (v / torch.sqrt((v * v).sum(1, keepdim=True) + self.eps**2)).unsqueeze(1)
        return torch.ones_like(d).unsqueeze(2), -g, g


class GraspLikelihood(Interconnection):
    """``h = p - [1 - (1 - σ((d₀ - d)/s_d) σ(k u)) (1 - σ((f - f₀)/s_f))]``: is the object grasped?

    Geometric evidence (the gripper is at the grasp point, ``d`` small, and commanded closed,
    ``u > 0``) and force evidence (the fingers press on the object, force ``f`` above ``f₀``)
    combine as independent causes (noisy-or). Through ``u`` the gripper action lies on the grasp
    goal's gradient path: closing raises ``p`` most when the gripper is at the object.

    Args:
        name: interconnection name.
        likelihood: estimator of ``p`` ``(B, 1)``.
        distance: estimator of the end-effector–grasp-point distance ``(B, 1)``.
        grip: gripper action ``(B, 1)`` (``+1`` closed, ``-1`` open).
        force: sensor of the finger contact force [N] ``(B, 1)``.
        d0, scale: distance threshold and scale of the geometric term [m].
        grip_gain: ``k``.
        f0, force_scale: force threshold and scale [N].
        updates: default ``(likelihood,)``.

    Residual dimension 1. Input order: ``(likelihood, distance, grip, force)``.
    """

    def __init__(self, name: str, likelihood: str, distance: str, grip: str, force: str, *, d0: float = 0.05,
                 scale: float = 0.05, grip_gain: float = 3.0, f0: float = 8.0, force_scale: float = 1.5,
                 updates=None, **kw):
        for what, v in (("scale", scale), ("force_scale", force_scale)):
            if not v > 0:
                raise ValueError(f"'{name}': {what} must be positive, got {v}")
        super().__init__(name, (likelihood, distance, grip, force), 1,
                         updates=(likelihood,) if updates is None else updates, **kw)
        self.d0, self.scale, self.grip_gain = float(d0), float(scale), float(grip_gain)
        self.f0, self.force_scale = float(f0), float(force_scale)

    def probability(self, d: torch.Tensor, u: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """``(B, 1)`` the grasp likelihood the evidence implies."""
        geo = torch.sigmoid((self.d0 - d) / self.scale) * torch.sigmoid(self.grip_gain * u)
        return 1.0 - (1.0 - geo) * (1.0 - torch.sigmoid((f - self.f0) / self.force_scale))

    def residual(self, p, d, u, f):
        return p - self.probability(d, u, f)
