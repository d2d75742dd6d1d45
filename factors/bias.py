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

    Args:
        name: interconnection name.
        state, bias: estimator names (both of dimension ``dim``).
        measurement: sensor name.
        updates: default ``(state,)``: the bias is considered, not estimated from the readings.
        gate, noise, robust: as :class:`wtfg.interconnection.Interconnection`.
    """

    def __init__(self, name: str, state: str, bias: str, measurement: str, dim: int, *, updates=None, **kw):
        super().__init__(name, (state, bias, measurement), dim, updates=(state,) if updates is None else updates,
                         **kw)

    def residual(self, x, b, z):
        return x + b - z

    def jacobians(self, x, b, z):
        B, m = x.shape
        eye = torch.eye(m, dtype=x.dtype).expand(B, m, m)
        return eye, eye, -eye
