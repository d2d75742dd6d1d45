"""The handover's fixed layout (world frame, metres): table, robot bases, object reference point.

Two Pandas face each other across the table along y: the giver (robot 0) at ``y = -BASE_Y``,
facing +y, the receiver (robot 1) at ``y = +BASE_Y``, facing -y. The bases are closer than
robosuite's stock opposed layout (±0.81 m) so that a handover point beside the wall lies inside
both arms' reach (a Panda reaches ≈ 0.85 m from its shoulder). Commands are 3-D end-effector
displacements in the world frame.
"""

from __future__ import annotations

import numpy as np

TABLE_TOP_Z = 0.8
TABLE_FULL_SIZE = (0.9, 1.4, 0.05)
BASE_Y = 0.62
BASE_Z = 0.912
BASE_YAW = (np.pi / 2, -np.pi / 2)
"""Nominal yaw of the giver's and the receiver's base (each faces the other)."""
OBJECT_REFERENCE = (0.0, -0.25, TABLE_TOP_Z)
"""Centre of the object's pickup region, on the giver's side of the wall."""
OBJECT_X_RANGE = (-0.1, 0.1)
OBJECT_Y_RANGE = (-0.05, 0.05)
ARMS = ("giver", "receiver")
CONTROL_HZ = 20
HORIZON = 500
MAX_DISPLACEMENT = 0.05
"""A unit displacement command asks the OSC controller for this many metres (robosuite's default)."""
LIFT_HEIGHT = 0.10
"""The object counts as lifted when its lowest point is this far above the table (robosuite's threshold)."""


def base_position(arm: int) -> np.ndarray:
    """World position of arm ``arm``'s base (0 giver, 1 receiver); a yaw perturbation turns it in place."""
    return np.array([0.0, (-1.0, 1.0)[arm] * BASE_Y, BASE_Z])
