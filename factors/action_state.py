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
        if self.gain.ndim == 0:
            if n != c:
                raise ValueError(f"Velocity: state dim {n} != action dim {c}; give gain= as an ({n}, {c}) matrix")
            return self.gain * torch.eye(n, dtype=torch.float64)
        return self.gain

    def predict(self, x, u):
        return x + self.dt * u @ self._S(x.shape[1], u.shape[1]).T

    def jacobians(self, x, u):
        B, n = x.shape
        S = self._S(n, u.shape[1])
        return torch.eye(n, dtype=x.dtype).expand(B, n, n), (self.dt * S).expand(B, *S.shape)

    def gtsam_factor(self, prev_key, key, controls, noise):
        """Linear motion: ``x_t - x_{t-1} - dt S u`` is GTSAM's ``BetweenFactorVector``."""
        import gtsam

        (u,) = controls
        delta = self.dt * (u @ self._S(noise.dim(), u.shape[1]).T)[0]
        return gtsam.BetweenFactorVector(prev_key, key, delta.numpy(), noise)


class Displacement(Velocity):
    """``x_t = x_{t-1} + S u``: the command is a displacement per step (``dt = 1``)."""

    def __init__(self, action: str, *, gain=1.0):
        super().__init__(action, 1.0, gain=gain)
