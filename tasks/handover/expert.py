"""The scripted handover expert (paper appendix E.3): a state machine on the true state.

The giver approaches the object from above, closes, lifts, carries it sideways to a sampled handover
point beside the reference wall and then towards the receiver; the receiver waits beside the wall
on its side, then, once the object is at the handover point, the receiver moves above its grasp
point and both reduce the distance between that grasp point and the receiver's end-effector (the
receiver descends onto it, the giver holds the handover pose and nudges the object towards it by at
most 2 cm horizontally); the receiver closes, the giver
opens and retreats. Commands are world-frame Cartesian displacements (see :mod:`.controller`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from wtfg.tasks.handover.layout import MAX_DISPLACEMENT

CARRY_Z = 1.0
"""Height of the object while it is carried and handed over [m]."""
DESCEND_PATIENCE = 25
"""Steps after which a stalled receiver descent (fingers on a tilted object) closes within 3 cm."""
SIDE_CLEARANCE = 0.15
"""Distance of the handover point from the wall's end along x: the Panda hand is ≈0.2 m wide there."""


def wall_handover_point(wall, side: float) -> np.ndarray:
    """``(3,)`` the handover point beside ``wall`` (a :class:`~.obstacles.Box`) on ``side`` (±1 along x)."""
    x = wall.center[0] + side * (wall.half_size[0] + SIDE_CLEARANCE)
    return np.array([x, wall.center[1], CARRY_Z])


@dataclass
class ExpertState:
    """The expert's phases and counters (one per episode)."""

    giver: str = "approach"
    receiver: str = "wait"
    timer: int = 0
    side: float = 1.0
    jitter: np.ndarray = field(default_factory=lambda: np.zeros(3))


class ScriptedExpert:
    """Scripted giver/receiver state machine.

    Args:
        seed: seeds the handover point (side of the wall and a small jitter).
        gain: proportional gain from the position error to the displacement command.
    """

    def __init__(self, seed: int = 0, gain: float = 1.0):
        self.rng = np.random.default_rng(seed)
        self.gain = float(gain)
        self.state = ExpertState()

    def reset(self, scenario, seed: int | None = None) -> None:
        """Start an episode: sample the handover point's side and jitter."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.state = ExpertState(side=float(self.rng.choice([-1.0, 1.0])),
                                 jitter=self.rng.uniform([-0.02, -0.01, -0.02], [0.02, 0.01, 0.03]))
        self.scenario = scenario

    def handover_point(self) -> np.ndarray:
        """Where the object's centre is handed over: beside the reference wall, at carry height."""
        return wall_handover_point(self.scenario.obstacles[0], self.state.side) + self.state.jitter

    def targets(self, obs: dict) -> tuple[np.ndarray, np.ndarray, float, float]:
        """One step of the state machine: the two end-effector targets and the two grip commands."""
        st = self.state
        ee_g, ee_r = obs["ee_pos"]
        gp_g, gp_r = obs["grasp_points"]
        obj = obs["object_pos"]
        hp = self.handover_point()
        offset_g = gp_g - obj
        grip_g, grip_r = -1.0, -1.0
        tgt_g, tgt_r = ee_g.copy(), ee_r.copy()
        # Receiver: wait beside the wall on its side, aligned with the handover point.
        wait_r = np.array([hp[0], hp[1] + 0.28, CARRY_Z])
        if st.giver == "approach":
            tgt_g = gp_g + [0, 0, 0.10]
            if np.linalg.norm(tgt_g - ee_g) < 0.015:
                st.giver = "descend"
        elif st.giver == "descend":
            tgt_g = gp_g + [0, 0, -0.003]
            if np.linalg.norm(tgt_g - ee_g) < 0.01:
                st.giver, st.timer = "close", 0
        elif st.giver == "close":
            tgt_g, grip_g = gp_g + [0, 0, -0.003], 1.0
            st.timer += 1
            if st.timer >= 8:
                st.giver = "lift"
        elif st.giver == "lift":
            grip_g = 1.0
            tgt_g = np.array([ee_g[0], ee_g[1], CARRY_Z + offset_g[2]])
            if abs(ee_g[2] - tgt_g[2]) < 0.02:
                st.giver = "sideways"
        elif st.giver == "sideways":
            grip_g = 1.0
            tgt_g = np.array([hp[0] + offset_g[0], ee_g[1], CARRY_Z + offset_g[2]])
            if abs(ee_g[0] - tgt_g[0]) < 0.02:
                st.giver = "to_handover"
        elif st.giver == "to_handover":
            grip_g = 1.0
            tgt_g = hp + offset_g
            if np.linalg.norm(obj - hp) < 0.02:
                st.giver = "transfer"
        elif st.giver == "transfer":
            grip_g = 1.0
            # Both reduce the distance between the object's receiver grasp point and the receiver.
            tgt_g = hp + offset_g
            if st.receiver in ("descend", "close"):  # a horizontal nudge of at most 2 cm towards the receiver
                nudge = 0.5 * (ee_r - gp_r) * [1.0, 1.0, 0.0]
                tgt_g = tgt_g + nudge * min(1.0, 0.02 / max(np.linalg.norm(nudge), 1e-9))
            if st.receiver == "hold":
                st.giver, st.timer = "release", 0
        elif st.giver == "release":
            st.timer += 1
            if st.timer >= 6:
                st.giver = "retreat"
        elif st.giver == "retreat":
            tgt_g = ee_g + [0, -0.05, 0.02]

        if st.receiver == "wait":
            tgt_r = wait_r
            if st.giver in ("transfer", "release", "retreat"):
                st.receiver = "approach"
        elif st.receiver == "approach":  # above the grasp point first: the fingers straddle it from above
            tgt_r = gp_r + [0, 0, 0.08]
            if np.linalg.norm(tgt_r - ee_r) < 0.015:
                st.receiver, st.timer = "descend", 0
        elif st.receiver == "descend":
            tgt_r = gp_r + [0, 0, -0.003]
            st.timer += 1
            err = np.linalg.norm(tgt_r - ee_r)
            if err < 0.01 or (st.timer > DESCEND_PATIENCE and err < 0.03):  # close anyway when the descent stalls
                st.receiver, st.timer = "close", 0
        elif st.receiver == "close":
            tgt_r, grip_r = gp_r + [0, 0, -0.003], 1.0
            st.timer += 1
            if st.timer >= 8:
                st.receiver = "hold"
        elif st.receiver == "hold":
            grip_r = 1.0
            tgt_r = ee_r + [0, 0.01, 0.005] if st.giver == "retreat" else ee_r
        return tgt_g, tgt_r, grip_g, grip_r

    def act(self, obs: dict) -> np.ndarray:
        """The ``(8,)`` environment action for ``obs``."""
        tgt_g, tgt_r, grip_g, grip_r = self.targets(obs)
        ee_g, ee_r = obs["ee_pos"]
        d_g = np.clip(self.gain * (tgt_g - ee_g) / MAX_DISPLACEMENT, -1, 1)
        d_r = np.clip(self.gain * (tgt_r - ee_r) / MAX_DISPLACEMENT, -1, 1)
        return np.concatenate([d_g, [grip_g], d_r, [grip_r]])
