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

    ``frame="reading"`` (2-D only): the same axes taken from the reading's bearing, ``u = z / ‖z‖``
    (the direction of the ray that returned it, which the sensor knows exactly): ``h`` is then linear
    in the state (``∂h/∂x = I``) and stays regular where the estimate is still at the origin (a
    target not yet seen, whose relative estimate rests on its prior), where the state's bearing is
    undefined. ``∂h/∂z = −I + (b_r I + b_t J)(I − u uᵀ) / ρ_z``.

    ``offset``: a known mean of the sensor's error, in the bias's frame, added to ``b`` (a ray-cast
    fix that never places a target short has a positive mean along the line of sight); the bias
    estimator then carries only the zero-mean part.

    Args:
        name: interconnection name.
        state, bias: estimator names (both of dimension ``dim``).
        measurement: sensor name.
        updates: default ``(state,)``: the bias is considered, not estimated from the readings.
        frame: ``"world"`` (the bias adds in the state's own axes), ``"bearing"`` or ``"reading"`` (above).
        offset: the error's known mean ``(dim,)`` in that frame (default zero).
        eps: the smoothing ``ε`` of the bearing's norm.
        gate, noise, robust: as :class:`wtfg.interconnection.Interconnection`.
    """

    FRAMES = ("world", "bearing", "reading")

    def __init__(self, name: str, state: str, bias: str, measurement: str, dim: int, *, updates=None,
                 frame: str = "world", offset=None, eps: float = 1e-9, **kw):
        if frame not in self.FRAMES:
            raise ValueError(f"'{name}': frame must be one of {self.FRAMES}, got {frame!r}")
        if frame != "world" and dim != 2:
            raise ValueError(f"'{name}': a bias in the {frame} frame needs a 2-D state, got dimension {dim}")
        super().__init__(name, (state, bias, measurement), dim, updates=(state,) if updates is None else updates,
                         **kw)
        self.frame, self.eps = frame, float(eps)
        offset = torch.as_tensor([0.0] * dim if offset is None else offset, dtype=torch.float64)
        if offset.shape != (dim,) or not bool(torch.isfinite(offset).all()):
            raise ValueError(f"'{name}': offset must be {dim} finite numbers (the error's known mean), "
                             f"got {offset.tolist()}")
        self.offset = offset

    def _axes(self, x):
        rho = torch.sqrt((x * x).sum(dim=1, keepdim=True) + self.eps**2)
        u = x / rho
        v = torch.stack((-u[:, 1], u[:, 0]), dim=1)
        return rho, u, v

    def residual(self, x, b, z):
        b = b + self.offset.to(b.dtype)
        if self.frame == "world":
            return x + b - z
        _, u, v = self._axes(x if self.frame == "bearing" else z)
        return x + b[:, :1] * u + b[:, 1:] * v - z

    def jacobians(self, x, b, z):
        B, m = x.shape
        eye = torch.eye(m, dtype=x.dtype).expand(B, m, m)
        if self.frame == "world":
            return eye, eye, -eye
        b = b + self.offset.to(b.dtype)
        rho, u, v = self._axes(x if self.frame == "bearing" else z)
        quarter = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=x.dtype)
        du = (eye - u.unsqueeze(2) * u.unsqueeze(1)) / rho.unsqueeze(2)  # ∂u/∂(x or z)
        rot = b[:, :1, None] * eye + b[:, 1:, None] * quarter  # b_r I + b_t J
        if self.frame == "bearing":
            return eye + rot @ du, torch.stack((u, v), dim=2), -eye
        return eye, torch.stack((u, v), dim=2), rot @ du - eye
