"""A planar LiDAR: rays cast through the pymunk world, distances and the identity of what they hit.

Shared by the search and pressure-plate environments. Ray ``k`` leaves the robot's centre at
angle ``2πk/n`` (world frame; the disc robots have no heading) and stops at the first shape it
meets that is not a ground robot. It reports the distance (``max_range`` when nothing is hit)
and the index of the marker it hit (a target or a plate, by the order of ``marker_ids``), or
``-1`` for a wall, an obstacle or nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from wtfg.tasks.planar.world import MARKER, SOLID, PlanarWorld


@dataclass(frozen=True)
class LidarScan:
    """One scan: ``distances`` ``(n,)`` [m], ``hits`` ``(n,)`` marker index or -1, ``angles`` ``(n,)``."""

    distances: np.ndarray
    hits: np.ndarray
    angles: np.ndarray

    def points(self, origin: np.ndarray) -> np.ndarray:
        """``(n, 2)`` world points where the rays end."""
        return origin + self.distances[:, None] * np.stack([np.cos(self.angles), np.sin(self.angles)], 1)


class Lidar:
    """``n`` rays of range ``max_range`` [m].

    Args:
        rays: number of rays (evenly spaced over the full circle).
        max_range: the range [m] measured from the robot's centre.
    """

    def __init__(self, rays: int = 12, max_range: float = 0.3):
        if rays < 1 or max_range <= 0:
            raise ValueError(f"Lidar: need rays >= 1 and max_range > 0, got rays={rays}, max_range={max_range}")
        self.rays, self.max_range = int(rays), float(max_range)
        self.angles = 2 * np.pi * np.arange(self.rays) / self.rays
        self._dirs = np.stack([np.cos(self.angles), np.sin(self.angles)], 1)

    def scan(self, world: PlanarWorld, origin, marker_ids: dict[str, int]) -> LidarScan:
        """Cast every ray from ``origin`` ``(2,)``; ``marker_ids`` maps marker names to indices."""
        import pymunk

        o = np.asarray(origin, dtype=float)
        mask = SOLID | MARKER
        filt = pymunk.ShapeFilter(mask=mask)
        dist = np.full(self.rays, self.max_range)
        hits = np.full(self.rays, -1, dtype=int)
        start = (float(o[0]), float(o[1]))
        for k, d in enumerate(self._dirs):
            end = o + self.max_range * d
            info = world.space.segment_query_first(start, (float(end[0]), float(end[1])), 0.0, filt)
            if info is None:
                continue
            dist[k] = info.alpha * self.max_range
            name = world.markers.get(info.shape)
            if name is not None and name in marker_ids:
                hits[k] = marker_ids[name]
        return LidarScan(dist, hits, self.angles.copy())
