"""The pressure-plate arena's geometry: two rooms split by a wall with a door gap, and a seeded layout.

The arena is ``[-2, 2]²``; the central wall runs along ``x = 0`` (``wall_thickness`` thick) with a
gap of ``door_width`` centred at ``y = door_y``. The left room is ``x < 0``, the right room
``x > 0``; a robot *has crossed* when its centre lies right of the wall's midline. One plate
lies in each room, the goal zone in the right room, and every ground robot starts in the left
room (so that the door must be opened from both sides, appendix D.3). Optional static obstacles
(the out-of-distribution sweeps) keep room for a robot around them and stay clear of the door.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LOW, HIGH = -2.0, 2.0
"""The arena ``[LOW, HIGH]²`` [m]."""


@dataclass(frozen=True)
class Layout:
    """Where everything starts: plates ``(2,)`` each, goal ``(2,)``, robots ``(N, 2)``, obstacles ``(K, 2)``."""

    plate_left: np.ndarray
    plate_right: np.ndarray
    goal: np.ndarray
    robots: np.ndarray
    quadrotor: np.ndarray
    obstacles: np.ndarray


def on_right(positions) -> np.ndarray:
    """Whether each position ``(..., 2)`` lies in the right room (centre past the wall's midline)."""
    return np.asarray(positions, dtype=float)[..., 0] > 0.0


def _sample(rng: np.random.Generator, lo, hi, clear: list[tuple[np.ndarray, float]], what: str,
            tries: int = 2000) -> np.ndarray:
    """One point uniform in the box ``[lo, hi]`` at least ``r`` from each ``(centre, r)`` of ``clear``."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    for _ in range(tries):
        p = rng.uniform(lo, hi)
        if all(float(np.linalg.norm(p - c)) >= r for c, r in clear):
            return p
    raise ValueError(f"could not place the {what} after {tries} draws: the room is too crowded "
                     "(ask for fewer robots or obstacles)")


def sample_layout(config, rng: np.random.Generator) -> Layout:
    """A seeded layout for a :class:`wtfg.tasks.pressure_plate.env.PressurePlateConfig`."""
    c = config
    m = c.ground_radius + 0.1  # room margin from the outer and the central walls
    w = c.wall_thickness / 2
    left_lo, left_hi = (LOW + m, LOW + m), (-w - m, HIGH - m)
    right_lo, right_hi = (w + m, LOW + m), (HIGH - m, HIGH - m)
    door = np.array([0.0, c.door_y])
    keep_door = (door, c.door_width / 2 + 2 * c.ground_radius + 0.1)
    pl = _sample(rng, left_lo, left_hi, [keep_door], "left plate")
    pr = _sample(rng, right_lo, right_hi, [keep_door], "right plate")
    goal = _sample(rng, right_lo, right_hi, [keep_door, (pr, c.plate_radius + c.goal_radius + 0.3)], "goal")
    clear = [keep_door, (pl, c.plate_radius + c.ground_radius + 0.05)]
    robots = []
    for i in range(c.robots):
        p = _sample(rng, left_lo, left_hi, clear, f"ground robot {i}")
        robots.append(p)
        clear.append((p, 2 * c.ground_radius + 0.05))
    obstacles = []
    gap = c.obstacle_radius + 2 * c.ground_radius + 0.05
    ob_clear = [(door, c.door_width / 2 + gap + 0.2), (pl, c.plate_radius + gap), (pr, c.plate_radius + gap),
                (goal, c.goal_radius + gap)] + [(r, c.ground_radius + gap) for r in robots]
    for k in range(c.obstacles):
        lo, hi = (left_lo, left_hi) if k % 2 == 0 else (right_lo, right_hi)
        pad = c.obstacle_radius + 2 * c.ground_radius - m + 0.05
        p = _sample(rng, np.add(lo, pad), np.subtract(hi, pad), ob_clear, f"obstacle {k}")
        obstacles.append(p)
        ob_clear.append((p, 2 * c.obstacle_radius + 2 * c.ground_radius + 0.05))
    quad = rng.uniform(LOW + 0.2, HIGH - 0.2, size=2)
    return Layout(pl, pr, goal, np.array(robots).reshape(c.robots, 2), quad,
                  np.array(obstacles).reshape(c.obstacles, 2))
