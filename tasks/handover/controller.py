"""The handover controller: a chosen candidate direction → a smoothed, scaled displacement command.

For each arm the command is ``c_t = α c_{t-1} + (1 - α) v g d``: the selected unit direction ``d``
scaled by the speed ``v`` and the candidate's gate ``g`` (so the reach path slows the arm as the
grasp point comes into reach), exponentially smoothed with ``α``. The gripper closes when the arm's
grasp goal is available, its gradient into the gripper action says closing lowers the cost and the
object is in reach, or when the arm already holds the object and its goal is still available;
otherwise it opens (the giver lets go once the receiver's grasp makes its goal unavailable).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from wtfg.tasks.handover.candidates import Candidates
from wtfg.tasks.handover.graph import GRIP_PATHS, name

from wtfg.config import option


@dataclass(frozen=True)
class ControllerConfig:
    """Handover controller options."""

    speed: float = option(0.6, "displacement command magnitude for a full-gain direction (1 = 5 cm goal offset)")
    smoothing: float = option(0.5, "exponential smoothing α of the displacement command")
    grasp_close: float = option(0.5, "close when the in-reach likelihood exceeds this")
    hold: float = option(0.5, "keep closed while the grasp likelihood exceeds this")


class HandoverController:
    """Stateful per-episode controller of both arms (see the module docstring)."""

    def __init__(self, config: ControllerConfig | None = None):
        config = config or ControllerConfig()
        if not 0 <= config.smoothing < 1:
            raise ValueError(f"smoothing must lie in [0, 1), got {config.smoothing}")
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Forget the previous commands."""
        self._previous: dict[str, torch.Tensor] = {}

    def displacement(self, candidates: Candidates, index: int | None) -> torch.Tensor:
        """``(3,)`` the command for candidate ``index`` of ``candidates`` (zero direction for ``None``)."""
        c = self.config
        if index is not None and not bool(candidates.valid[index]):
            raise ValueError(f"candidate {index} of the {candidates.arm} is masked invalid; it cannot be executed")
        target = torch.zeros(3, dtype=torch.float64)
        if index is not None:
            target = c.speed * candidates.gains[index] * candidates.directions[index]
        prev = self._previous.get(candidates.arm, torch.zeros(3, dtype=torch.float64))
        cmd = (c.smoothing * prev + (1 - c.smoothing) * target).clamp(-1.0, 1.0)
        self._previous[candidates.arm] = cmd
        return cmd

    def grip(self, result, arm: str) -> torch.Tensor:
        """``(1,)`` the gripper command of ``arm`` (``+1`` close, ``-1`` open)."""
        c = self.config
        goal = GRIP_PATHS[arm][0]
        if not result.goal_available[goal]:
            return torch.tensor([-1.0], dtype=torch.float64)
        b = result.beliefs
        if float(b[name("grasp", arm)].mean[0]) > c.hold:
            return torch.tensor([1.0], dtype=torch.float64)
        grad = next(g for p, g in zip(result.paths.paths, result.paths.gradients) if p.trace == GRIP_PATHS[arm])
        close = float(grad[0]) < 0 and float(b[name("reach", arm)].mean[0]) > c.grasp_close
        return torch.tensor([1.0 if close else -1.0], dtype=torch.float64)
