"""The simulated sensor driver of the handover graph: robosuite observations → graph measurements.

:class:`HandoverDriver` implements :class:`wtfg.drivers.Driver` over a :class:`HandoverEnv`. The
end-effector pose sensor reads the joint angles and computes the site position with Panda forward
kinematics (:class:`wtfg.factors.kinematics.PandaKinematics`, at each base's pose); the object
pose sensor reads the object's position; the obstacle AABB sensor publishes the active boxes padded
to four (inactive slots have zero size); the force sensor sums the finger–object contact forces.
Swapping this driver for one on hardware is the sim-to-real step.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import numpy as np
import torch
from wtfg.tasks.handover.env import HandoverEnv, ground_truth
from wtfg.tasks.handover.graph import name
from wtfg.tasks.handover.layout import ARMS, BASE_YAW, CONTROL_HZ, base_position

from wtfg.drivers import Frame


class HandoverDriver:
    """:class:`wtfg.drivers.Driver` of the handover simulation.

    Args:
        env: the environment (one shared across episodes: its robosuite model is rebuilt at reset).
        options: passed to ``env.reset`` (e.g. ``{"scenario": ...}``).

    A policy that needs the episode's scenario or seed at its ``reset(frame)`` reads them here
    (``info["scenario"]``, :attr:`seed`).
    """

    def __init__(self, env: HandoverEnv, options: dict | None = None):
        self.env = env
        self.options = options
        self.seed: int | None = None
        """The seed of the last reset."""
        self.obs: dict | None = None
        self.info: dict = {}
        self.kinematics = None
        self._done = False
        self.sim_time = 0.0
        """Seconds spent in ``env.step`` since the last reset."""

    def reset(self, seed: int | None = None) -> Frame:
        """Reset the environment (scenario drawn from ``seed``) and return the first frame."""
        from wtfg.factors.kinematics import PandaKinematics

        self.obs, self.info = self.env.reset(seed=seed, options=self.options)
        self.seed = seed
        yaws = self.info["scenario"].yaw_offsets
        self.kinematics = [PandaKinematics(base_position(i), BASE_YAW[i] + yaws[i]) for i in range(2)]
        self._done, self.steps, self.sim_time = False, 0, 0.0
        return self._frame({})

    def step(self, actions: Mapping[str, np.ndarray]) -> Frame:
        """Apply the graph's actions (``disp_*``, ``grip_*``) and return the next frame."""
        parts = []
        for arm in ARMS:
            d = np.asarray(actions.get(name("disp", arm), np.zeros(3)), float).reshape(3)
            u = np.asarray(actions.get(name("grip", arm), -np.ones(1)), float).reshape(1)
            parts += [d, u]
        a = np.concatenate(parts)
        t0 = time.perf_counter()
        self.obs, _, term, trunc, self.info = self.env.step(a)
        self.sim_time += time.perf_counter() - t0
        self.steps += 1
        self._done = bool(term or trunc)
        applied = {}
        for i, arm in enumerate(ARMS):
            applied[name("disp", arm)] = np.clip(a[4 * i: 4 * i + 3], -1, 1)
            applied[name("grip", arm)] = np.clip(a[4 * i + 3: 4 * i + 4], -1, 1)
        return self._frame(applied)

    @property
    def done(self) -> bool:
        """Success or the horizon."""
        return self._done

    def measurements(self, obs: dict) -> dict[str, np.ndarray]:
        """The graph's sensor readings from an observation."""
        z = {"object_pos": obs["object_pos"], "obstacles": obs["obstacles"].reshape(-1)}
        for i, arm in enumerate(ARMS):
            with torch.no_grad():
                z[name("ee_pos", arm)] = self.kinematics[i].end_effector(torch.as_tensor(obs["joint_pos"][i])).numpy()
            z[name("grip_force", arm)] = obs["grip_force"][i: i + 1]
        return z

    def _frame(self, applied) -> Frame:
        o = self.obs
        truth = ground_truth(o, self.info.get("success", False))
        return Frame(self.steps, self.steps / CONTROL_HZ, self.measurements(o), applied, truth)
