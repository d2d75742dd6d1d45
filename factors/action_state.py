"""Action → state: forward models by which actions move estimated quantities."""

from __future__ import annotations

import torch

from wtfg.components import ProcessModel


class Velocity(ProcessModel):
    """``x_t = x_{t-1} + dt · S u``: a velocity command moves (a slice of) the state.

    Args:
        action: the action's name.
        dt: control period in seconds.
        gain: scalar or ``(n, c)`` matrix ``S`` mapping the command into the state (default
            identity, requiring ``c = n``); a negative gain gives the robot-frame view of a
            world point (``x_rel`` moves against the robot's velocity).
    """

    def __init__(self, action: str, dt: float, *, gain=1.0):
        super().__init__((action,))
        self.dt = float(dt)
        self.gain = torch.as_tensor(gain, dtype=torch.float64)

    def _S(self, n: int, c: int) -> torch.Tensor:
        """``dt · S`` as an ``(n, c)`` matrix (cached per shape)."""
        cache = self.__dict__.setdefault("_dtS", {})
        if (n, c) not in cache:
            if self.gain.ndim == 0:
                if n != c:
                    raise ValueError(f"Velocity: state dim {n} != action dim {c}; give gain= as an ({n}, {c}) matrix")
                S = self.gain * torch.eye(n, dtype=torch.float64)
            else:
                S = self.gain
            cache[(n, c)] = (self.dt * S, torch.eye(n, dtype=torch.float64))
        return cache[(n, c)][0]

    def predict(self, x, u):
        return x + u @ self._S(x.shape[1], u.shape[1]).T

    def jacobians(self, x, u):
        B, n = x.shape
        dtS = self._S(n, u.shape[1])
        return self._dtS[(n, u.shape[1])][1].expand(B, n, n), dtS.expand(B, *dtS.shape)

    def gtsam_factor(self, prev_key, key, controls, noise):
        """Linear motion: ``x_t - x_{t-1} - dt S u`` is GTSAM's ``BetweenFactorVector``."""
        import gtsam

        (u,) = controls
        delta = (u @ self._S(noise.dim(), u.shape[1]).T)[0]
        return gtsam.BetweenFactorVector(prev_key, key, delta.numpy(), noise)


class Displacement(Velocity):
    """``x_t = x_{t-1} + S u``: the command is a displacement per step (``dt = 1``)."""

    def __init__(self, action: str, *, gain=1.0):
        super().__init__(action, 1.0, gain=gain)
