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
        bounds: ``(low, high)``: the state stops there, ``x_t = clip(x_{t-1} + dt S u, low, high)``
            (a robot at a wall of its arena, as a simulator clamps it). A component clipped by more
            than ``margin`` no longer depends on ``x_{t-1}`` or ``u`` (its Jacobian rows are zero, so
            its predicted variance is the process noise alone: the robot is at the wall). Default: unbounded.
        margin: a component whose unclipped move ends less than this beyond a bound keeps the
            Jacobian rows of the free motion (its variance), although its mean is clipped: from an
            estimate that close to the wall the robot may or may not have reached it. Give a few
            stds of the position estimate; 0 (the default): the exact derivative of the clip.
    """

    def __init__(self, action: str, dt: float, *, gain=1.0, bounds: tuple[float, float] | None = None,
                 margin: float = 0.0):
        super().__init__((action,))
        self.dt = float(dt)
        self.gain = torch.as_tensor(gain, dtype=torch.float64)
        if bounds is not None:
            low, high = (float(b) for b in bounds)
            if not high > low:
                raise ValueError(f"Velocity: bounds must be (low, high) with high > low, got {bounds}")
            bounds = (low, high)
        self.bounds = bounds
        if not margin >= 0:
            raise ValueError(f"Velocity: margin must be >= 0, got {margin}")
        self.margin = float(margin)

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
        moved = x + u @ self._S(x.shape[1], u.shape[1]).T
        return moved if self.bounds is None else torch.clamp(moved, *self.bounds)

    def jacobians(self, x, u):
        B, n = x.shape
        dtS = self._S(n, u.shape[1])
        F, G = self._dtS[(n, u.shape[1])][1].expand(B, n, n), dtS.expand(B, *dtS.shape)
        if self.bounds is None:
            return F, G
        moved = x + u @ dtS.T
        low, high = self.bounds[0] - self.margin, self.bounds[1] + self.margin
        free = ((moved >= low) & (moved <= high)).to(x.dtype).unsqueeze(-1)  # margin 0: as torch.clamp
        return F * free, G * free

    def gtsam_factor(self, prev_key, key, controls, noise):
        """Linear motion: ``x_t - x_{t-1} - dt S u`` is GTSAM's ``BetweenFactorVector`` (unbounded only)."""
        if self.bounds is not None:
            return None
        import gtsam

        (u,) = controls
        delta = (u @ self._S(noise.dim(), u.shape[1]).T)[0]
        return gtsam.BetweenFactorVector(prev_key, key, delta.numpy(), noise)


class Displacement(Velocity):
    """``x_t = x_{t-1} + S u``: the command is a displacement per step (``dt = 1``)."""

    def __init__(self, action: str, *, gain=1.0):
        super().__init__(action, 1.0, gain=gain)
