"""Distances to axis-aligned box obstacles: analytic, and smoothed by Gaussian-weighted samples.

The signed distance of a point ``p`` to a box (centre ``c``, half-size ``s``) is, with
``q = |p - c| - s``, ``‖max(q, 0)‖ + min(max_i q_i, 0)``: the Euclidean distance outside, minus
the depth inside. It is exact but only piecewise smooth (its gradient jumps across the box's
edges and faces), so the handover graph's end-effector–obstacle distance is its Gaussian-weighted
average over a fixed 3×3×3 grid of samples ``p + σ ε`` around the point, each sample taking the
nearest active box. Where the distance is affine over the samples (in front of a face, farther
than ``σ√3`` from every edge) the average equals the analytic distance exactly (the grid is
symmetric); near edges it is a smooth upper bound.
"""

from __future__ import annotations

import itertools

import torch

from wtfg.interconnection import Interconnection

INACTIVE_DISTANCE = 10.0
"""Distance reported for a padded (inactive) box slot: far beyond any workspace."""


def box_signed_distance(points: torch.Tensor, centers: torch.Tensor, half_sizes: torch.Tensor) -> torch.Tensor:
    """Signed distance of ``points`` ``(..., 3)`` to boxes ``(..., K, 3)`` (broadcast). Returns ``(..., K)``.

    Boxes with a non-positive half-size are inactive padding and get :data:`INACTIVE_DISTANCE`.
    """
    q = (points.unsqueeze(-2) - centers).abs() - half_sizes
    outside = torch.sqrt((q.clamp_min(0.0) ** 2).sum(-1) + 1e-18)
    inside = q.max(dim=-1).values.clamp_max(0.0)
    d = outside + inside
    active = (half_sizes > 0).all(dim=-1)
    return torch.where(active, d, torch.full_like(d, INACTIVE_DISTANCE))


def sample_grid(sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(27, 3)`` offsets ``σ ε``, ``ε ∈ {-1, 0, 1}³``, and their normalised Gaussian weights ``(27,)``."""
    eps = torch.tensor(list(itertools.product((-1.0, 0.0, 1.0), repeat=3)), dtype=torch.float64)
    w = torch.exp(-0.5 * (eps**2).sum(1))
    return sigma * eps, w / w.sum()


def smoothed_box_distance(points: torch.Tensor, boxes: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian-sample-smoothed distance of ``points`` ``(B, 3)`` to the nearest of ``boxes`` ``(B, 6K)``.

    ``boxes`` rows hold ``K`` AABBs as ``(cx, cy, cz, sx, sy, sz)`` (centre, half-size). Returns ``(B, 1)``.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (B, 3), got {tuple(points.shape)}")
    if boxes.ndim != 2 or boxes.shape[1] % 6:
        raise ValueError(f"boxes must be (B, 6K) rows of centre and half-size, got {tuple(boxes.shape)}")
    B = boxes.shape[0]
    bx = boxes.reshape(B, -1, 6)
    offsets, w = sample_grid(sigma)
    samples = points.unsqueeze(1) + offsets.to(points.dtype)  # (B, S, 3)
    d = box_signed_distance(samples, bx[:, None, :, :3], bx[:, None, :, 3:])  # (B, S, K)
    return (d.min(dim=-1).values * w.to(points.dtype)).sum(-1, keepdim=True)


class SmoothedBoxDistance(Interconnection):
    """``h = d - d̃(p; boxes)``: a distance estimate equals the smoothed distance to the nearest box.

    Args:
        name: interconnection name.
        distance: estimator of the distance ``(B, 1)``.
        point: estimator of the point (an end-effector position) ``(B, 3)``.
        boxes: sensor of the padded AABBs ``(B, 6K)`` (inactive slots: zero half-size).
        sigma: spread of the samples [m].
        updates: default ``(distance,)``: the distance is derived, the point is not pulled by it.
        noise, robust: as :class:`wtfg.interconnection.Interconnection`.

    Residual dimension 1. Input order: ``(distance, point, boxes)``.
    """

    def __init__(self, name: str, distance: str, point: str, boxes: str, *, sigma: float = 0.02,
                 updates=None, **kw):
        if not sigma > 0:
            raise ValueError(f"'{name}': sigma must be positive, got {sigma}")
        super().__init__(name, (distance, point, boxes), 1, updates=(distance,) if updates is None else updates, **kw)
        self.sigma = float(sigma)

    def residual(self, d, p, boxes):
        return d - smoothed_box_distance(p, boxes, self.sigma)
