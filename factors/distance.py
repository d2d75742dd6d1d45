"""Distances: the (smoothed) Euclidean distance between two points, and planar range-bearing."""

from __future__ import annotations

import math

import torch
from wtfg.factors.frames import _check_width, _infer_heading

from wtfg.interconnection import Interconnection


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``(-π, π]`` (derivative 1 everywhere except at the jumps)."""
    return math.pi - torch.remainder(math.pi - a, 2 * math.pi)


class Distance(Interconnection):
    """``h = d - ρ(a - b)``, ``ρ(v) = sqrt(‖v‖² + ε²)``: the distance between two points.

    The smoothing ``ε`` (default ``1e-6``, in the points' units) keeps the residual and its
    Jacobians finite and differentiable where the points coincide; it biases the distance by
    at most ``ε`` there and by ``ε²/(2‖a - b‖)`` elsewhere. Jacobians:
    ``∂h/∂d = 1``, ``∂h/∂a = -(a - b)ᵀ/ρ``, ``∂h/∂b = +(a - b)ᵀ/ρ``.

    Args:
        name: interconnection name.
        distance: estimator (or sensor) of the distance ``(B, 1)``.
        a, b: the two points, estimators or sensors of equal dimension ``(B, n)``.
        eps: the smoothing ``ε``.
        noise, updates, robust: as :class:`wtfg.interconnection.Interconnection`.

    Residual dimension 1. Input order: ``(distance, a, b)``.
    """

    def __init__(self, name: str, distance: str, a: str, b: str, *, eps: float = 1e-6, **kw):
        super().__init__(name, (distance, a, b), 1, **kw)
        self.eps = float(eps)

    def _rho(self, d, a, b):
        if d.ndim != 2 or d.shape[1] != 1:
            raise ValueError(f"'{self.name}': the distance input must be (B, 1), got {tuple(d.shape)}")
        if a.shape != b.shape:
            raise ValueError(f"'{self.name}': points of different shapes {tuple(a.shape)} and {tuple(b.shape)}")
        v = a - b
        return v, torch.sqrt((v * v).sum(dim=1, keepdim=True) + self.eps**2)

    def residual(self, d, a, b):
        _, rho = self._rho(d, a, b)
        return d - rho

    def jacobians(self, d, a, b):
        v, rho = self._rho(d, a, b)
        g = (v / rho).unsqueeze(1)  # (B, 1, n)
        return torch.ones_like(d).unsqueeze(2), -g, g


class RangeBearing2D(Interconnection):
    """``h = z - [ρ, φ - θ]`` with the bearing residual wrapped to ``(-π, π]``.

    ``ρ = sqrt(Δx² + Δy² + ε²)`` and ``φ = atan2(Δy, Δx)`` for ``Δ = t - r``; ``θ`` is the
    robot's heading (its third component) when it has one, else 0. With ``q = Δx² + Δy²``:

    * range row: ``∂/∂t = -Δᵀ/ρ``, ``∂/∂r_xy = +Δᵀ/ρ``;
    * bearing row: ``∂/∂t = [Δy, -Δx]/q``, ``∂/∂r_xy = [-Δy, Δx]/q``, ``∂/∂θ = 1``;
    * ``∂h/∂z = I``.

    ``q`` is clamped below at ``ε²`` so the Jacobians stay finite where the target sits on the
    robot (the bearing is meaningless there anyway).

    Args:
        name: interconnection name.
        target: estimator of the target's world position ``(B, 2)``.
        robot: estimator of the robot pose ``(x, y)`` or ``(x, y, θ)``.
        measurement: sensor ``(range, bearing)`` ``(B, 2)``, bearing in radians in the robot's frame.
        heading: whether the robot input carries ``θ`` as its third component (``None``: inferred
            from its width, 2 or 3).
        eps: the smoothing ``ε`` of the range (default ``1e-6``).
        noise, updates, robust: as :class:`wtfg.interconnection.Interconnection`.

    Residual dimension 2. Input order: ``(target, robot, measurement)``.
    """

    def __init__(self, name: str, target: str, robot: str, measurement: str, *,
                 heading: bool | None = None, eps: float = 1e-6, **kw):
        super().__init__(name, (target, robot, measurement), 2, **kw)
        self.heading = heading
        self.eps = float(eps)

    def _geometry(self, t, r, z):
        _check_width(f"'{self.name}' target", t, 2)
        _check_width(f"'{self.name}' measurement", z, 2)
        heading = _infer_heading(self.name, self.heading, r.shape[1])
        delta = t - r[:, :2]
        q = (delta * delta).sum(dim=1)
        return heading, delta, q

    def residual(self, t, r, z):
        heading, delta, q = self._geometry(t, r, z)
        rho = torch.sqrt(q + self.eps**2)
        phi = torch.atan2(delta[:, 1], delta[:, 0])
        if heading:
            phi = phi - r[:, 2]
        return torch.stack((z[:, 0] - rho, wrap_angle(z[:, 1] - phi)), dim=1)

    def jacobians(self, t, r, z):
        return self.linearize(t, r, z)[1]

    def linearize(self, t, r, z):
        """Residual and Jacobians from one evaluation of the geometry."""
        heading, delta, q = self._geometry(t, r, z)
        B, nr = r.shape
        rho = torch.sqrt(q + self.eps**2)
        phi = torch.atan2(delta[:, 1], delta[:, 0])
        if heading:
            phi = phi - r[:, 2]
        res = torch.stack((z[:, 0] - rho, wrap_angle(z[:, 1] - phi)), dim=1)
        qb = q.clamp_min(self.eps**2)
        dx, dy = delta[:, 0], delta[:, 1]
        J_t = torch.stack((
            torch.stack((-dx / rho, -dy / rho), dim=1),
            torch.stack((dy / qb, -dx / qb), dim=1),
        ), dim=1)
        cols = [-J_t]
        if heading:
            cols.append(torch.stack((torch.zeros_like(dx), torch.ones_like(dx)), dim=1).unsqueeze(2))
        used = 2 + int(heading)
        if nr > used:
            cols.append(torch.zeros(B, 2, nr - used, dtype=t.dtype))
        J_r = torch.cat(cols, dim=2) if len(cols) > 1 else cols[0]
        return res, (J_t, J_r, torch.eye(2, dtype=t.dtype).expand(B, 2, 2))


class BeamRange(Interconnection):
    """``h = s(x) − (‖z‖ − r)``: a LiDAR beam's range to a disc of radius ``r``, read from a fix ``z``.

    A ray-cast LiDAR returns, per beam, the distance at which the beam meets the first shape; a fix
    ``z = (s + r) e`` places the disc's centre one radius beyond that hit along the beam ``e = z / ‖z‖``
    (the search env's ``lidar_targets``). For a disc centred at ``x`` the beam meets its rim at
    ``s(x) = x·e − sqrt(r² − (x·v)²)`` (``v`` the beam's left normal): the fix's error is not noise but
    this geometry — exact along the beam, a bounded offset across it that repeats while the beam
    stays the same and jumps at a change of beam. Read as a range along the known beam, the fix has no
    error to model; what it says across the beam (the disc meets it: ``|x·v| < r``) is not used.
    Where the estimate puts the disc off the beam (``|x·v| ≥ 0.9 r``) the rim term is held at its value
    there (the beam would graze the disc), so the Jacobian stays finite.

    Alone it is not a position fix: it says nothing across the beam, and an estimate still far off
    the beam (a target's prior) takes the range along the wrong line with the range's small noise. On
    the search graph it needs the across-beam information beside it (measured in results/README.md).

    Residual dimension 1; Jacobians by autograd. Input order: ``(state, fix)``; ``fix`` a 2-D sensor
    (its noise, folded, is the range's).

    Args:
        name: interconnection name.
        state: the disc's centre relative to the sensor, an estimator ``(B, 2)``.
        fix: the fix sensor ``(B, 2)``.
        radius: the disc's radius ``r``.
        gate, noise, robust: as :class:`wtfg.interconnection.Interconnection`.
    """

    def __init__(self, name: str, state: str, fix: str, radius: float, **kw):
        if not radius > 0:
            raise ValueError(f"'{name}': radius must be > 0 (the disc the beam meets), got {radius}")
        super().__init__(name, (state, fix), 1, updates=(state,), **kw)
        self.radius = float(radius)

    def residual(self, x, z):
        rho = torch.sqrt((z * z).sum(dim=1, keepdim=True) + 1e-18)
        e = z / rho
        v = torch.stack((-e[:, 1], e[:, 0]), dim=1)
        across = (x * v).sum(dim=1, keepdim=True)
        bound = 0.9 * self.radius
        across = torch.clamp(across, -bound, bound)
        s = (x * e).sum(dim=1, keepdim=True) - torch.sqrt(self.radius**2 - across * across)
        return s - (rho - self.radius)
