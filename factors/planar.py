"""Planar robots: wheel odometry as a process model, ranges to beacons as an interconnection."""

from __future__ import annotations

import math

import torch

from wtfg.components import ProcessModel
from wtfg.interconnection import Interconnection

DT = torch.float64


class PlanarOdometry(ProcessModel):
    """Wheel odometry of a planar pose ``(x, y, θ)`` driven by ``u = (d, Δθ)``.

    The midpoint (second-order Runge–Kutta) convention: the robot drives the distance ``d``
    along the heading halfway through the turn, ``φ = θ + Δθ/2``,

    ``f(x, u) = (x + d cos φ, y + d sin φ, θ + Δθ)``,

    which equals GTSAM's ``Pose2`` composition with the local step ``(d cos(Δθ/2), d sin(Δθ/2), Δθ)``.
    ``θ`` is not wrapped: the state is a vector and the process residual ``x_t − f(x_{t−1}, u)``
    stays continuous (any residual comparing headings must wrap its difference).

    Jacobians: ``F = ∂f/∂x = [[1, 0, −d sin φ], [0, 1, d cos φ], [0, 0, 1]]``,
    ``G = ∂f/∂u = [[cos φ, −½ d sin φ], [sin φ, ½ d cos φ], [0, 1]]``.

    Process noise grows with the motion: ``Q = G Σ_u Gᵀ + σ₀² I`` with
    ``Σ_u = diag((α_d d)² + σ_d², (α_θ Δθ)² + (β_θ d)² + σ_θ²)``; a step without motion (an
    asynchronous measurement between odometry readings) adds only the floor ``σ₀² I``.

    **A steady heading drift** (``heading_drift=True``): wheels of slightly different radii turn the
    robot by ``c`` radians per metre that the odometry does not report. The state is then
    ``(x, y, θ, c)`` with ``c`` a calibration that the ranges estimate on line: the turn is
    ``Δθ + c d`` (in ``φ`` and in ``θ``), and ``c`` walks by ``drift_walk`` per step (its own
    process noise; the floor applies to the pose only). The Jacobians gain the ``c`` column
    ``[−½ d² sin φ, ½ d² cos φ, d, 1]`` and ``∂φ/∂d = c/2``.

    Args:
        action: the odometry action's name, ``(d, Δθ)`` per reading.
        distance_scale: ``α_d``, relative error of the distance.
        turn_scale: ``α_θ``, relative error of the heading change.
        drift: ``β_θ``, random heading error per metre driven [rad/m].
        distance_floor, turn_floor: ``σ_d`` [m], ``σ_θ`` [rad] per reading.
        floor: ``σ₀``, isotropic floor of every step (keeps ``Q`` positive definite).
        heading_drift: estimate a steady heading drift ``c`` [rad/m] as a fourth state.
        drift_walk: std of ``c``'s change per step [rad/m].
    """

    def __init__(self, action: str = "odometry", *, distance_scale: float = 0.05, turn_scale: float = 0.05,
                 drift: float = 0.01, distance_floor: float = 1e-3, turn_floor: float = 1e-3,
                 floor: float = 1e-4, heading_drift: bool = False, drift_walk: float = 1e-6):
        super().__init__((action,))
        self.distance_scale, self.turn_scale, self.drift = float(distance_scale), float(turn_scale), float(drift)
        self.distance_floor, self.turn_floor, self.floor = float(distance_floor), float(turn_floor), float(floor)
        self.heading_drift, self.drift_walk = bool(heading_drift), float(drift_walk)
        if not self.drift_walk > 0:
            raise ValueError(f"PlanarOdometry: drift_walk must be > 0 (the drift state's process noise), "
                             f"got {drift_walk}")

    @property
    def dim(self) -> int:
        """The state's dimension: 3, or 4 with the heading drift."""
        return 4 if self.heading_drift else 3

    def state(self, pose, drift: float = 0.0) -> list[float]:
        """The model's state for a pose ``(x, y, θ)``: the pose, and the heading drift where the state has one."""
        return [float(v) for v in pose] + ([float(drift)] if self.heading_drift else [])

    def _split(self, x, u):
        if x.ndim != 2 or x.shape[1] != self.dim:
            what = "(x, y, θ, c)" if self.heading_drift else "(x, y, θ)"
            raise ValueError(f"PlanarOdometry: the state must be (B, {self.dim}) = {what}, got {tuple(x.shape)}")
        if u.ndim != 2 or u.shape[1] != 2:
            raise ValueError(f"PlanarOdometry: the control must be (B, 2) = (d, Δθ), got {tuple(u.shape)}")
        d, dth = u[:, 0], u[:, 1]
        c = x[:, 3] if self.heading_drift else torch.zeros_like(d)
        turn = dth + c * d
        phi = x[:, 2] + 0.5 * turn
        return d, turn, c, torch.cos(phi), torch.sin(phi)

    def predict(self, x, u):
        d, turn, c, cs, sn = self._split(x, u)
        out = [x[:, 0] + d * cs, x[:, 1] + d * sn, x[:, 2] + turn]
        if self.heading_drift:
            out.append(c)
        return torch.stack(out, dim=1)

    def _G(self, d, c, cs, sn):
        zero, one = torch.zeros_like(d), torch.ones_like(d)
        rows = [torch.stack((cs - 0.5 * c * d * sn, -0.5 * d * sn), 1),
                torch.stack((sn + 0.5 * c * d * cs, 0.5 * d * cs), 1), torch.stack((c, one), 1)]
        if self.heading_drift:
            rows.append(torch.stack((zero, zero), 1))
        return torch.stack(rows, 1)

    def jacobians(self, x, u):
        d, turn, c, cs, sn = self._split(x, u)
        zero, one = torch.zeros_like(d), torch.ones_like(d)
        rows = [[one, zero, -d * sn], [zero, one, d * cs], [zero, zero, one]]
        if self.heading_drift:
            rows[0].append(-0.5 * d * d * sn)
            rows[1].append(0.5 * d * d * cs)
            rows[2].append(d)
            rows.append([zero, zero, zero, one])
        F = torch.stack([torch.stack(r, 1) for r in rows], 1)
        return F, self._G(d, c, cs, sn)

    def noise(self, x, u):
        d, turn, c, cs, sn = self._split(x, u)
        dth = u[:, 1]
        var_d = (self.distance_scale * d) ** 2 + self.distance_floor**2
        var_t = (self.turn_scale * dth) ** 2 + (self.drift * d) ** 2 + self.turn_floor**2
        G = self._G(d, c, cs, sn)[0]
        Q = G @ torch.diag(torch.stack((var_d[0], var_t[0]))) @ G.T
        floor = [self.floor**2] * 3 + ([self.drift_walk**2] if self.heading_drift else [])
        return Q + torch.diag(torch.tensor(floor, dtype=x.dtype))


class BeaconRange(Interconnection):
    """``h = r − (k ‖b − p‖ + β)``: a (scaled, biased) range from a planar pose to a beacon.

    ``p`` is the pose's position (its first two components; a heading is ignored), ``b`` the
    beacon's position — a known constant or an estimator —, ``k`` the range scale — a known
    constant (default 1) or an estimator — and ``β`` the range bias — a known constant (default 0)
    or an estimator. A ranging radio whose clock rate or assumed propagation speed is off measures
    ``k ≈ 1 + ε`` times the distance (the Plaza radios read 7 % long, ``wtfg estimate plaza``); an
    offset in its timing adds ``β``. With ``ρ = sqrt(‖b − p‖² + ε²)`` and ``v = b − p``:
    ``∂h/∂p = [k vᵀ/ρ, 0…]``, ``∂h/∂r = 1``, ``∂h/∂b = −k vᵀ/ρ``, ``∂h/∂k = −ρ``, ``∂h/∂β = −1``.

    Args:
        name: interconnection name.
        pose: estimator of the robot pose ``(x, y[, θ, …])``.
        measurement: sensor of the range ``(B, 1)``.
        beacon: estimator of the beacon position ``(B, 2)``; exclusive with ``position``.
        position: the known beacon position ``(x, y)``; exclusive with ``beacon``.
        scale: estimator of the range scale ``(B, 1)``, or ``None``.
        gain: known range scale when ``scale`` is ``None``.
        bias: estimator of the range bias ``(B, 1)``, or ``None``.
        offset: known range bias when ``bias`` is ``None``.
        eps: the smoothing ``ε`` of the distance.
        noise, updates, robust: as :class:`wtfg.interconnection.Interconnection` (``robust=``
            gives a Huber noise model: ranges with outliers).

    Residual dimension 1. Input order: ``(pose, measurement[, beacon][, scale][, bias])``.
    """

    def __init__(self, name: str, pose: str, measurement: str, *, beacon: str | None = None, position=None,
                 scale: str | None = None, gain: float = 1.0, bias: str | None = None, offset: float = 0.0,
                 eps: float = 1e-6, **kw):
        if (beacon is None) == (position is None):
            raise ValueError(f"'{name}': give exactly one of beacon= (an estimator) and position= (a constant)")
        if not (math.isfinite(gain) and gain > 0):
            raise ValueError(f"'{name}': the known range scale gain= must be a positive number, got {gain!r}")
        inputs = [pose, measurement] + [n for n in (beacon, scale, bias) if n is not None]
        super().__init__(name, inputs, 1, **kw)
        self.has_beacon, self.has_scale, self.has_bias = beacon is not None, scale is not None, bias is not None
        self.position = None if position is None else torch.as_tensor(position, dtype=DT).reshape(1, 2)
        self.gain, self.offset, self.eps = float(gain), float(offset), float(eps)

    def _parts(self, values):
        p, r = values[0], values[1]
        if p.ndim != 2 or p.shape[1] < 2:
            raise ValueError(f"'{self.name}': the pose must be (B, >=2), got {tuple(p.shape)}")
        k = 2
        b = values[k] if self.has_beacon else self.position.expand(p.shape[0], 2)
        k += self.has_beacon
        scale = values[k] if self.has_scale else None
        k += self.has_scale
        beta = values[k] if self.has_bias else None
        v = b - p[:, :2]
        rho = torch.sqrt((v * v).sum(dim=1, keepdim=True) + self.eps**2)
        return p, r, v, rho, scale, beta

    def residual(self, *values):
        _, r, _, rho, scale, beta = self._parts(values)
        k = scale if scale is not None else self.gain
        return r - k * rho - (beta if beta is not None else self.offset)

    def jacobians(self, *values):
        p, r, v, rho, scale, beta = self._parts(values)
        k = scale.unsqueeze(2) if scale is not None else self.gain
        g = k * (v / rho).unsqueeze(1)  # (B, 1, 2)
        Jp = torch.cat((g, torch.zeros(p.shape[0], 1, p.shape[1] - 2, dtype=p.dtype)), dim=2)
        out = [Jp, torch.ones_like(r).unsqueeze(2)]
        if self.has_beacon:
            out.append(-g)
        if self.has_scale:
            out.append(-rho.unsqueeze(2))
        if self.has_bias:
            out.append(-torch.ones_like(beta).unsqueeze(2))
        return tuple(out)
