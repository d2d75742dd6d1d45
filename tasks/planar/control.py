"""Velocity commands of the 2-D tasks' robots.

Shared by the search and pressure-plate policies: a robot follows a goal by descending its
gradient into a velocity, clipped in norm to the robot's speed (:func:`clip_norm`).
"""

from __future__ import annotations

import numpy as np
import torch


def clip_norm(v: torch.Tensor | np.ndarray, limit: float) -> torch.Tensor | np.ndarray:
    """``v`` scaled down to norm ``limit`` if longer (a tensor or an array)."""
    n = float(v.norm()) if isinstance(v, torch.Tensor) else float(np.sqrt(np.dot(v, v)))
    return v * (limit / n) if n > limit else v
