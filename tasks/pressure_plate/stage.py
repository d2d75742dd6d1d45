"""The pressure-plate task's internal stage machine and its team reward (paper appendix D.3).

Stages (each entered from the previous one only, at most one transition per step):

* **0** — one robot presses the left plate while the others go through the door. ``0 → 1``
  when the left plate is pressed and every *other* robot has crossed to the right room; the
  robot pressing it then is recorded as the *left-plate robot*.
* **1** — the right plate must be pressed so that the left-plate robot can cross. ``1 → 2``
  once the right plate has been pressed during stage 1 and the left-plate robot has crossed.
* **2** — everyone goes to the goal. ``2 → 3`` (done) when all robots are in the goal zone.

The reward (shared by the team) per step:

* time penalty ``-0.01``;
* goal reaching ``+10`` per robot that reaches the goal zone for the first time;
* completion bonus ``+20`` when all robots are in the goal zone at once;
* plate holding ``+0.5`` per robot pressing the plate the stage asks for (stage 0: the left
  plate, stage 1: the right plate; stage 2: none), judged on the stage at the start of the step.

**Departure (the hold budget).** Paid as D.3 says, on every step and for every pressing robot,
the holding reward is a trap: a team that parks on the left plate for a 300-step episode earns
320–380 per robot, one that solves the puzzle 66–73, so PPO learns to park. By default
(:attr:`~wtfg.tasks.pressure_plate.env.PressurePlateConfig.hold_steps` = 20) the reward is paid
to one pressing robot per step (``+0.5``, not ``+0.5`` per robot) and for at most 20 steps per
stage: holding is worth at most 10 per stage, one robot's goal reward. ``hold_steps = -1``
restores the paper's reward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TIME_PENALTY, GOAL_REWARD, COMPLETION_BONUS, HOLD_REWARD = -0.01, 10.0, 20.0, 0.5
UNLIMITED = -1
"""``hold_steps`` value for the paper's unbounded holding reward."""
STAGES = 3
"""Stages to complete: ``0 → 1``, ``1 → 2`` and ``2 → done``; the metric divides by it."""


def robots_at_goal(positions: np.ndarray, goal: np.ndarray, reach: float) -> np.ndarray:
    """``(..., N)`` whether each robot is in the goal zone: its centre within ``reach`` of the goal centre.

    ``positions`` is ``(N, 2)`` (one step) or ``(T, N, 2)`` (a trajectory).

    The one definition of the goal rule: the env's :attr:`StepFacts.at_goal`, its termination and
    the episode's success (all robots at once,
    :meth:`~wtfg.tasks.pressure_plate.env.PressurePlateEnv.all_at_goal`) and the episode figure's
    count of robots at the goal all read it.
    """
    return np.linalg.norm(np.asarray(positions) - goal, axis=-1) <= reach


@dataclass(frozen=True)
class StepFacts:
    """What the stage machine reads each step (all from the true state).

    Attributes:
        on_left: ``(N,)`` whether each robot stands on the left plate.
        on_right_plate: ``(N,)`` whether each robot stands on the right plate.
        crossed: ``(N,)`` whether each robot is in the right room.
        at_goal: ``(N,)`` whether each robot is in the goal zone (:func:`robots_at_goal`).
    """

    on_left: np.ndarray
    on_right_plate: np.ndarray
    crossed: np.ndarray
    at_goal: np.ndarray


class StageMachine:
    """Tracks the stage of one episode (see the module docstring).

    Attributes:
        stage: the current stage, 0 to 3 (3: all robots at the goal after stage 2).
        left_robot: index of the left-plate robot (``None`` before ``0 → 1``).
        entered_at: the step at which each stage 1, 2, 3 was entered (``-1``: not yet).
    """

    def __init__(self, robots: int):
        if robots < 1:
            raise ValueError(f"StageMachine: need at least one robot, got {robots}")
        self.robots = robots
        self.reset()

    def reset(self) -> None:
        """Back to stage 0."""
        self.stage = 0
        self.left_robot: int | None = None
        self._right_pressed = False
        self.entered_at = [-1] * STAGES

    def update(self, facts: StepFacts, step: int) -> int:
        """Advance on this step's facts (at most one stage); returns the new stage."""
        on_left = np.asarray(facts.on_left, dtype=bool)
        crossed = np.asarray(facts.crossed, dtype=bool)
        if any(len(np.asarray(a)) != self.robots for a in (on_left, facts.on_right_plate, crossed, facts.at_goal)):
            raise ValueError(f"StageMachine: facts must have one entry per robot ({self.robots})")
        before = self.stage
        if self.stage == 0:
            for i in np.flatnonzero(on_left):
                if np.delete(crossed, i).all():
                    self.stage, self.left_robot = 1, int(i)
                    break
        elif self.stage == 1:
            self._right_pressed |= bool(np.any(facts.on_right_plate))
            if self._right_pressed and crossed[self.left_robot]:
                self.stage = 2
        elif self.stage == 2 and np.all(facts.at_goal):
            self.stage = 3
        if self.stage != before:
            self.entered_at[self.stage - 1] = int(step)
        return self.stage

    @property
    def fraction(self) -> float:
        """Stages completed / 3."""
        return self.stage / STAGES


def pressing(stage: int, on_left, on_right_plate) -> int:
    """How many robots press the plate that ``stage`` asks for (0: left, 1: right, else none)."""
    if stage == 0:
        return int(np.sum(on_left))
    if stage == 1:
        return int(np.sum(on_right_plate))
    return 0


def holding_reward(stage: int, on_left, on_right_plate, hold_steps: int = UNLIMITED, held: int = 0) -> float:
    """The plate-holding term of one step.

    ``hold_steps = -1`` (:data:`UNLIMITED`): ``+0.5`` per robot pressing the stage's plate (the
    paper). Otherwise ``+0.5`` if any robot presses it and fewer than ``hold_steps`` steps of this
    stage have paid already (``held``), else 0.
    """
    n = pressing(stage, on_left, on_right_plate)
    if hold_steps == UNLIMITED:
        return HOLD_REWARD * n
    if hold_steps < 0:
        raise ValueError(f"holding_reward: hold_steps must be >= 0 or {UNLIMITED} (unlimited), got {hold_steps}")
    return HOLD_REWARD if n and held < hold_steps else 0.0


def team_reward(stage: int, facts: StepFacts, newly_at_goal: int, hold_steps: int = UNLIMITED,
                held: int = 0) -> float:
    """The shared reward of one step; ``stage`` is the stage at the start of the step.

    ``hold_steps`` and ``held`` (steps of ``stage`` that paid the holding reward so far): see
    :func:`holding_reward`.
    """
    r = TIME_PENALTY + GOAL_REWARD * newly_at_goal + holding_reward(stage, facts.on_left, facts.on_right_plate,
                                                                    hold_steps, held)
    if np.all(facts.at_goal):
        r += COMPLETION_BONUS
    return r
