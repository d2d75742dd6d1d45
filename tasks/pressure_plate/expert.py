"""The pressure-plate expert oracle (paper appendix E.3): which target each ground robot should go to.

:func:`assign` is the rule on a state (robot positions, plate positions, who presses a plate):

* **all robots in the right room** — everyone to the goal;
* **mixed** — the right-room robot closest to the right plate holds it, the other right-room
  robots go to the goal; in the left room, if the door is closed the robot closest to the left
  plate goes to it (to open the door) and the others to the door, if the door is open all of
  them go through the door;
* **all robots in the left room** — door closed: the robot closest to the left plate holds it,
  the others go to the door; door open: all go to the door.

"The door is open" is read, for the left room, as *held open by a robot other than the one the
rule would send to the left plate*: the robot standing on the left plate is what opens the door,
so its own press does not count as a reason for it to leave (the literal reading makes the
holder step off, the door close and the holder return, every few steps). Two robots on the
left plate, or a right-plate holder, do open the door for the left room.

:class:`PressurePlateExpert` applies the rule to a step of the AICON graph (the robots' and the
plates' estimates) and labels, per robot, the goal and its steepest gradient path.
"""

from __future__ import annotations

import numpy as np
from wtfg.tasks.pressure_plate.graph import DOOR, GOAL, PLATE_LEFT, PLATE_RIGHT, TARGETS, PressurePlateNames

from wtfg.graph import StepResult


def assign(positions, plate_left, plate_right, pressing) -> np.ndarray:
    """The E.3 assignment: one index into :data:`TARGETS` per robot.

    Args:
        positions: ``(N, 2)`` robot positions (the right room is ``x > 0``).
        plate_left, plate_right: ``(2,)`` plate centres.
        pressing: ``(N,)`` bool, whether each robot stands on a plate (either one).

    Returns:
        ``(N,)`` int labels (``PLATE_LEFT``, ``PLATE_RIGHT``, ``DOOR``, ``GOAL``).
    """
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    pressing = np.asarray(pressing, dtype=bool).reshape(-1)
    if len(pressing) != len(p):
        raise ValueError(f"assign: {len(p)} positions but {len(pressing)} pressing flags")
    right = p[:, 0] > 0.0
    labels = np.full(len(p), GOAL)
    if right.all():
        return labels
    if right.any():
        r = np.flatnonzero(right)
        labels[r[np.argmin(np.linalg.norm(p[r] - plate_right, axis=1))]] = PLATE_RIGHT
    left = np.flatnonzero(~right)
    holder = left[np.argmin(np.linalg.norm(p[left] - plate_left, axis=1))]
    held_open = bool(np.delete(pressing, holder).any())
    labels[left] = DOOR
    if not held_open:
        labels[holder] = PLATE_LEFT
    return labels


class PressurePlateExpert:
    """The E.3 oracle on the graph's beliefs: a labeller of gradient paths per robot and step.

    Args:
        names: the graph's names.
        plate_radius: a robot presses a plate when its estimate lies within this of the plate's.
    """

    def __init__(self, names: PressurePlateNames, plate_radius: float):
        self.names, self.plate_radius = names, float(plate_radius)

    def state(self, result: StepResult) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(positions (N, 2), plate_left, plate_right, pressing (N,))`` from the estimates."""
        b, n = result.beliefs, self.names
        pos = np.array([b[r].mean.numpy() for r in n.robots])
        pl, pr = (b[p].mean.numpy() for p in n.plates)
        pressing = (np.linalg.norm(pos - pl, axis=1) <= self.plate_radius) | (
            np.linalg.norm(pos - pr, axis=1) <= self.plate_radius)
        return pos, pl, pr, pressing

    def labels(self, result: StepResult) -> np.ndarray:
        """``(N,)`` target index per robot (into :data:`TARGETS`)."""
        return assign(*self.state(result))

    def label_goals(self, result: StepResult) -> dict[str, str]:
        """``{robot action: goal name}``, the quadrotor's being the map goal."""
        n = self.names
        out = {a: n.goals[i][k] for i, (a, k) in enumerate(zip(n.actions, self.labels(result)))}
        out[n.drone_action] = n.map_goal
        return out

    def path_labels(self, result: StepResult) -> dict[str, int | None]:
        """``{action: index}`` into ``result.paths.for_action(action)``: the steepest path of the labelled
        goal (``None`` when it has none)."""
        out = {}
        for action, goal in self.label_goals(result).items():
            ap = result.paths.for_action(action)
            idx = [k for k, p in enumerate(ap.paths) if p.goal == goal]
            out[action] = None if not idx else max(idx, key=lambda k: float(ap.gradients[k].norm()))
        return out


def label_names(labels) -> list[str]:
    """The target names of integer labels."""
    return [TARGETS[int(k)] for k in labels]

