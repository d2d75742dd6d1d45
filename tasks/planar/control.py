"""Velocity commands of the 2-D tasks' robots.

Shared by the search and pressure-plate policies: a robot follows a goal by descending its
gradient into a velocity, clipped in norm to the robot's speed (:func:`clip_norm`).
"""

from __future__ import annotations

import torch


def clip_norm(v: torch.Tensor, limit: float) -> torch.Tensor:
    """``v`` scaled down to norm ``limit`` if longer."""
    n = float(v.norm())
    return v * (limit / n) if n > limit else v
