"""The quadrotor's downward grid sensor over a ``G × G`` grid of an arena.

Shared by the search and pressure-plate environments. A cell is *seen* in a step when its
centre lies within the sensing radius of the quadrotor; for each seen cell the sensor reports
its occupancy (1 where an obstacle or an uncollected entity of interest covers the cell
centre's cell, 0 where it is free), flipped with probability ``flip`` (the sensor noise). Cells
are indexed row-major, ``index = row · G + col``, row along ``y``, col along ``x``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GridSpec:
    """A ``size × size`` grid over the square ``[low, high]²``."""

    low: float = -1.0
    high: float = 1.0
    size: int = 10

    def __post_init__(self):
        if self.size < 1 or not self.high > self.low:
            raise ValueError(f"grid: need size >= 1 and high > low, got size={self.size}, [{self.low}, {self.high}]")

    @property
    def cell(self) -> float:
        """Cell side [m]."""
        return (self.high - self.low) / self.size

    @property
    def cells(self) -> int:
        """``G²``."""
        return self.size * self.size

    def centres(self) -> np.ndarray:
        """``(G², 2)`` cell centres (x, y), row-major (computed once per grid; read-only)."""
        out = self.__dict__.get("_centres")  # a frozen dataclass: cached beside its fields
        if out is None:
            c = self.low + (np.arange(self.size) + 0.5) * self.cell
            xx, yy = np.meshgrid(c, c)
            out = np.stack([xx.ravel(), yy.ravel()], 1)
            out.flags.writeable = False
            self.__dict__["_centres"] = out
        return out

    def index_of(self, p) -> np.ndarray:
        """Cell index of each point ``(..., 2)`` (points on the border go to the nearest cell)."""
        q = np.floor((np.asarray(p, dtype=float) - self.low) / self.cell).astype(int)
        q = np.clip(q, 0, self.size - 1)
        return q[..., 1] * self.size + q[..., 0]

    def cell_coordinates(self, p) -> np.ndarray:
        """``(..., 2)`` continuous (col, row) coordinates: ``(p - low) / cell``; cell ``(i, j)`` spans ``[i, i+1)``."""
        return (np.asarray(p, dtype=float) - self.low) / self.cell


def seen_cells(spec: GridSpec, position, radius: float) -> np.ndarray:
    """``(G²,)`` bool: the cells whose centre lies within ``radius`` of ``position``."""
    d = spec.centres() - np.asarray(position, dtype=float)
    return (d * d).sum(1) <= radius * radius


def occupancy_of(spec: GridSpec, discs: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """``(G²,)`` 0/1: a cell is occupied when any disc ``(centre, radius)`` has its centre in it or
    covers the cell's centre."""
    occ = np.zeros(spec.cells)
    centres = spec.centres()
    for c, r in discs:
        c = np.asarray(c, dtype=float)
        occ[spec.index_of(c)] = 1.0
        occ[((centres - c) ** 2).sum(1) <= r * r] = 1.0
    return occ


def grid_reading(spec: GridSpec, position, radius: float, occupancy: np.ndarray, rng: np.random.Generator,
                 flip: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """One reading of the grid sensor: ``(seen (G²,) 0/1, values (G²,) 0/1, zero where unseen)``."""
    seen = seen_cells(spec, position, radius)
    values = np.where(seen, occupancy, 0.0)
    if flip > 0:
        flips = (rng.random(spec.cells) < flip) & seen
        values = np.where(flips, 1.0 - values, values)
    return seen.astype(float), values
