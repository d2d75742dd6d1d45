"""The pressure-plate environment as a :class:`wtfg.drivers.Driver`: its readings under the graph's sensor names."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from wtfg.tasks.pressure_plate.env import QUADROTOR, PressurePlateEnv
from wtfg.tasks.pressure_plate.graph import PressurePlateNames

from wtfg.drivers import Frame


class PressurePlateDriver:
    """Feeds a pressure-plate graph from a :class:`PressurePlateEnv`; actions by the graph's action names.

    Attributes:
        episode_return: the team reward summed since the last reset.
    """

    def __init__(self, env: PressurePlateEnv, names: PressurePlateNames):
        if len(names.robots) != env.config.robots:
            raise ValueError(f"the graph has {len(names.robots)} ground robots but the environment "
                             f"{env.config.robots}: build both from the same PressurePlateConfig")
        self.env, self.names = env, names
        self.episode_return = 0.0

    def reset(self, seed: int | None = None) -> Frame:
        """Reset the environment (seeded) and return the first frame."""
        self.env.reset(seed=seed)
        self.episode_return = 0.0
        return self._frame({})

    def step(self, actions: Mapping[str, np.ndarray]) -> Frame:
        """Apply the velocities (by action name, clipped to the speeds) and return the next frame."""
        n, env = self.names, self.env
        agents = dict(zip(n.actions, env.robot_agents))
        agents[n.drone_action] = QUADROTOR
        applied = {}
        for action, agent in agents.items():
            v = np.asarray(actions.get(action, np.zeros(2)), dtype=float)
            space = env.action_space(agent)
            applied[action] = np.clip(v, space.low, space.high)
        _, rewards, _, _, _ = env.step({agents[a]: v for a, v in applied.items()})
        self.episode_return += float(rewards[QUADROTOR])
        return self._frame(applied)

    @property
    def done(self) -> bool:
        """Whether the episode has ended."""
        return self.env.finished

    def _frame(self, actions) -> Frame:
        r, n = self.env.readings, self.names
        z = {"drone_position": r["drone_position"], "map_seen": r["grid_seen"], "map_values": r["grid_values"],
             "door_sighting": r["door_sighting"], "goal_sighting": r["goal_sighting"],
             "door_open_seen": np.array([r["door_open"]])}
        for plate, v in r["plate_sightings"].items():
            z[f"{plate}_sighting"] = v
        for k, v in r["obstacle_sightings"].items():
            z[f"{n.obstacles[k]}_sighting"] = v
        for robot, p, fixes in zip(n.robots, r["robot_positions"], r["lidar_plates"]):
            z[f"{robot}_position"] = p
            for plate, v in fixes.items():
                z[f"{robot}_lidar_{plate}"] = v
        return Frame(self.env.steps, self.env.steps * self.env.config.dt, z, actions, self.env.ground_truth())
