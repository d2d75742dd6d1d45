"""Sensor biases: a slowly varying error state and the measurement that reads through it.

A sensor whose error repeats from reading to reading (a ray-cast LiDAR fix keeps the error of its
angular bin while the robot approaches along one bearing) is not white noise: folded as if it were,
every repeated reading counts as new evidence and the estimate grows overconfident. Modelled as a
bias state ``b`` that the reading adds, ``z = x + b + v``, with ``b`` a first-order Gauss–Markov
process, and *considered* rather than estimated (the fix updates ``x`` only, and the estimators track
their cross-covariances, :mod:`wtfg.correlations`), a repeated reading is counted once.
"""

from __future__ import annotations

import math

import torch

from wtfg.components import ProcessModel
from wtfg.interconnection import Interconnection


class GaussMarkov(ProcessModel):
    """``b_t = a b_{t-1}``, ``a = exp(-1 / τ)``: a first-order Gauss–Markov process of time constant ``τ`` steps.

    With process noise ``(1 - a²) σ²`` and prior ``N(0, σ²)`` it is stationary with std ``σ`` and
    correlation ``a^k`` over ``k`` steps (:meth:`stationary_noise`).
    """

    def __init__(self, time_constant: float):
        if not time_constant > 0:
            raise ValueError(f"GaussMarkov: time_constant is in steps and must be > 0, got {time_constant}")
        super().__init__(())
        self.time_constant = float(time_constant)
        self.a = math.exp(-1.0 / self.time_constant)

    def stationary_noise(self, std: float) -> float:
        """The process noise variance that keeps the std at ``std``."""
        return (1.0 - self.a**2) * std**2

    def predict(self, x, *controls):
        return self.a * x

    def jacobians(self, x, *controls):
        B, n = x.shape
        return (self.a * torch.eye(n, dtype=x.dtype).expand(B, n, n),)

    def gtsam_factor(self, prev_key, key, controls, noise):
        return None


class BiasedMeasurement(Interconnection):
    """``h(x, b, z) = x + b - z``: the sensor ``measurement`` reads the estimator ``state`` with the error ``bias``.

    ``frame="bearing"`` (2-D only): the bias lives in the frame of the state's own bearing,
    ``h = x + b_r u + b_t v − z`` with ``u = x / ‖x‖`` and ``v`` the left normal of ``u``: a sensor
    whose repeating error has its own axes along and across the line of sight (a ray-cast fix is
    accurate in range and coarse in bearing), so the bias estimator's covariance can be
    ``diag(σ_r², σ_t²)`` while the robot's bearing turns. Jacobians: ``∂h/∂b = [u, v]``,
    ``∂h/∂x = I + (b_r I + b_t J)(I − u uᵀ) / ρ`` (``J`` the quarter turn, ``ρ = sqrt(‖x‖² + ε²)``).

    Args:
        name: interconnection name.
        state, bias: estimator names (both of dimension ``dim``).
        measurement: sensor name.
        updates: default ``(state,)``: the bias is considered, not estimated from the readings.
        frame: ``"world"`` (the bias adds in the state's own axes) or ``"bearing"`` (above).
        eps: the smoothing ``ε`` of the bearing's norm.
        gate, noise, robust: as :class:`wtfg.interconnection.Interconnection`.
    """

    def __init__(self, name: str, state: str, bias: str, measurement: str, dim: int, *, updates=None,
                 frame: str = "world", eps: float = 1e-9, **kw):
        if frame not in ("world", "bearing"):
            raise ValueError(f"'{name}': frame must be 'world' or 'bearing', got {frame!r}")
        if frame == "bearing" and dim != 2:
            raise ValueError(f"'{name}': a bias in the bearing frame needs a 2-D state, got dimension {dim}")
        super().__init__(name, (state, bias, measurement), dim, updates=(state,) if updates is None else updates,
                         **kw)
        self.frame, self.eps = frame, float(eps)

    def _axes(self, x):
        rho = torch.sqrt((x * x).sum(dim=1, keepdim=True) + self.eps**2)
        u = x / rho
        v = torch.stack((-u[:, 1], u[:, 0]), dim=1)
        return rho, u, v

    def residual(self, x, b, z):
        if self.frame == "world":
            return x + b - z
        _, u, v = self._axes(x)
        return x + b[:, :1] * u + b[:, 1:] * v - z

    def jacobians(self, x, b, z):
        B, m = x.shape
        eye = torch.eye(m, dtype=x.dtype).expand(B, m, m)
        if self.frame == "world":
            return eye, eye, -eye
        rho, u, v = self._axes(x)
        quarter = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=x.dtype)
        du = (eye - u.unsqueeze(2) * u.unsqueeze(1)) / rho.unsqueeze(2)  # ∂u/∂x
        rot = b[:, :1, None] * eye + b[:, 1:, None] * quarter  # b_r I + b_t J
        return eye + rot @ du, torch.stack((u, v), dim=2), -eye
