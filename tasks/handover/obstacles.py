"""Box obstacles of the handover: the reference wall between the arms and the optional extra boxes.

All boxes are axis-aligned (AABB: centre and half-size, world frame, metres). The reference box is a
wall across the line between the two arms, so that carrying the object straight from the giver to
the receiver runs into it; its position and length (extent along x) are randomised. The extra boxes
of the "number of obstacles" condition come in a fixed order: right side, left side, overhead, each
randomised as well. The geometry constants here are the task's layout (see :mod:`.layout`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from wtfg.tasks.handover.layout import TABLE_TOP_Z

MAX_OBSTACLES = 4
OBSTACLE_ORDER = ("reference", "right", "left", "overhead")


@dataclass(frozen=True)
class Box:
    """An axis-aligned box obstacle: ``center`` ``(3,)`` and ``half_size`` ``(3,)`` in metres."""

    name: str
    center: tuple[float, float, float]
    half_size: tuple[float, float, float]

    def __post_init__(self):
        if len(self.center) != 3 or len(self.half_size) != 3:
            raise ValueError(f"box '{self.name}': center and half_size need 3 components each")
        if min(self.half_size) <= 0:
            raise ValueError(f"box '{self.name}': half sizes must be positive, got {self.half_size}")

    @property
    def aabb(self) -> np.ndarray:
        """``(6,)``: centre then half-size (what the obstacle AABB sensor publishes)."""
        return np.array([*self.center, *self.half_size], dtype=float)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance of ``points`` ``(N, 3)`` to the box (0 inside). Returns ``(N,)``."""
        q = np.abs(np.asarray(points, float) - np.asarray(self.center)) - np.asarray(self.half_size)
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1)


@dataclass(frozen=True)
class ObstacleRanges:
    """Sampling ranges of the reference wall (uniform; metres).

    The training support is the default; the obstacle OOD condition widens the shift or the footprint.
    """

    shift_x: tuple[float, float] = (-0.03, 0.03)
    shift_y: tuple[float, float] = (-0.03, 0.03)
    half_length: tuple[float, float] = (0.10, 0.16)
    half_thickness: tuple[float, float] = (0.03, 0.03)
    height: tuple[float, float] = (0.34, 0.40)


def sample_obstacles(rng: np.random.Generator, count: int = 1, ranges: ObstacleRanges = ObstacleRanges()) -> list[Box]:
    """The first ``count`` boxes of :data:`OBSTACLE_ORDER`, each randomised.

    Args:
        rng: the episode's generator.
        count: 1 to :data:`MAX_OBSTACLES`.
        ranges: the reference wall's ranges (the extra boxes have fixed ranges).
    """
    if not 1 <= count <= MAX_OBSTACLES:
        raise ValueError(f"obstacle count must be 1..{MAX_OBSTACLES}, got {count}")
    u = rng.uniform
    hx, hy, h = u(*ranges.half_length), u(*ranges.half_thickness), u(*ranges.height)
    boxes = [Box("reference", (u(*ranges.shift_x), u(*ranges.shift_y), TABLE_TOP_Z + h / 2), (hx, hy, h / 2))]
    side_h = u(0.30, 0.40)
    for name, sign in (("right", 1.0), ("left", -1.0)):
        boxes.append(Box(name, (sign * u(0.52, 0.58), u(-0.04, 0.04), TABLE_TOP_Z + side_h / 2),
                         (u(0.04, 0.06), u(0.05, 0.08), side_h / 2)))
    boxes.append(Box("overhead", (u(-0.03, 0.03), u(-0.03, 0.03), u(1.40, 1.45)), (u(0.14, 0.18), u(0.10, 0.14), 0.03)))
    return boxes[:count]


def padded_aabbs(boxes: list[Box]) -> tuple[np.ndarray, np.ndarray]:
    """``(MAX_OBSTACLES, 6)`` AABBs padded with zeros and the ``(MAX_OBSTACLES,)`` activity mask."""
    if len(boxes) > MAX_OBSTACLES:
        raise ValueError(f"at most {MAX_OBSTACLES} obstacles, got {len(boxes)}")
    out = np.zeros((MAX_OBSTACLES, 6))
    mask = np.zeros(MAX_OBSTACLES, dtype=bool)
    for i, b in enumerate(boxes):
        out[i], mask[i] = b.aabb, True
    return out, mask
