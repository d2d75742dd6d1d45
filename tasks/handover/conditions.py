"""Evaluation conditions of the handover (paper table ``tab:handover_eval_conditions``).

One factor varies at a time; :func:`sample_scenario` draws an episode's :class:`Scenario` (boxes,
object type and pickup position, base yaw perturbations) from a condition and a seeded generator.
The number of obstacles (1 to 4) is a separate argument and combines with any condition.

===================  ==========================================================================
condition            variation
===================  ==========================================================================
in_distribution      one box (unless ``obstacles`` says more), hammer, training ranges
robot_yaw            each base's yaw perturbed uniformly in [-0.5, 0.5] rad
obstacle_shift       wall shifted outside the training support: |Δx| in [0.06, 0.10] m
obstacle_large       larger wall footprint: half-length in [0.18, 0.22] m, half-thickness 0.05 m
object_x             pickup position shifted outside the training support along x: |x| in [0.12, 0.16]
object_y             pickup position shifted along y: |y| in [0.07, 0.10] (both away from and
                     towards the wall)
cylinder             object type: solid cylinder
hollow_cylinder      object type: hollow cylinder
wrench               object type: ratcheting wrench built from primitives
===================  ==========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from wtfg.tasks.handover.layout import OBJECT_REFERENCE, OBJECT_X_RANGE, OBJECT_Y_RANGE
from wtfg.tasks.handover.objects import object_spec
from wtfg.tasks.handover.obstacles import Box, ObstacleRanges, sample_obstacles

CONDITIONS = ("in_distribution", "robot_yaw", "obstacle_shift", "obstacle_large", "object_x", "object_y",
              "cylinder", "hollow_cylinder", "wrench")


@dataclass(frozen=True)
class Scenario:
    """One episode's world: what the environment builds at reset.

    Attributes:
        obstacles: the active boxes (reference first).
        object_kind: see :data:`wtfg.tasks.handover.objects.OBJECT_TYPES`.
        object_xy: ``(2,)`` the object's pickup position on the table (world frame).
        yaw_offsets: ``(2,)`` the giver's and the receiver's base yaw perturbation [rad].
        condition: the condition it was drawn from.
    """

    obstacles: tuple[Box, ...]
    object_kind: str = "hammer"
    object_xy: tuple[float, float] = (OBJECT_REFERENCE[0], OBJECT_REFERENCE[1])
    yaw_offsets: tuple[float, float] = (0.0, 0.0)
    condition: str = "in_distribution"
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        object_spec(self.object_kind)
        if not self.obstacles:
            raise ValueError("a handover scenario needs at least the reference obstacle")


def _signed(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.choice([-1.0, 1.0]) * rng.uniform(lo, hi))


def sample_scenario(rng: np.random.Generator, condition: str = "in_distribution", obstacles: int = 1) -> Scenario:
    """Draw an episode's :class:`Scenario` under ``condition`` with ``obstacles`` active boxes."""
    if condition not in CONDITIONS:
        raise ValueError(f"unknown handover condition {condition!r}: choose one of {', '.join(CONDITIONS)}")
    ranges = ObstacleRanges()
    if condition == "obstacle_shift":
        dx = _signed(rng, 0.06, 0.10)
        ranges = ObstacleRanges(shift_x=(dx, dx))
    elif condition == "obstacle_large":
        ranges = ObstacleRanges(half_length=(0.18, 0.22), half_thickness=(0.05, 0.05))
    boxes = tuple(sample_obstacles(rng, obstacles, ranges))
    x = OBJECT_REFERENCE[0] + rng.uniform(*OBJECT_X_RANGE)
    y = OBJECT_REFERENCE[1] + rng.uniform(*OBJECT_Y_RANGE)
    if condition == "object_x":
        x = OBJECT_REFERENCE[0] + _signed(rng, 0.12, 0.16)
    elif condition == "object_y":
        y = OBJECT_REFERENCE[1] + _signed(rng, 0.07, 0.10)
    yaws = (0.0, 0.0)
    if condition == "robot_yaw":
        yaws = (float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5)))
    kind = condition if condition in ("cylinder", "hollow_cylinder", "wrench") else "hammer"
    return Scenario(boxes, kind, (float(x), float(y)), yaws, condition)
