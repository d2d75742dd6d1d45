"""The search environment as a :class:`wtfg.drivers.Driver`: its readings under the graph's sensor names."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from wtfg.tasks.search.env import GROUND, QUADROTOR, SearchEnv
from wtfg.tasks.search.graph import SearchNames

from wtfg.drivers import Frame


class SearchDriver:
    """Feeds a search graph from a :class:`SearchEnv`; actions by the graph's action names.

    Args:
        env: the environment.
        names: the graph's names (from :func:`wtfg.tasks.search.graph.build_search_graph`).

    Attributes:
        episode_return: the team reward summed since the last reset.
        collected_at: the step at which each target was collected (``-1``: not yet).
        frame: the last frame returned (the privileged policies read its ground truth).
    """

    def __init__(self, env: SearchEnv, names: SearchNames):
        self.env, self.names = env, names
        self.episode_return = 0.0

    def reset(self, seed: int | None = None) -> Frame:
        """Reset the environment (seeded) and return the first frame."""
        self.env.reset(seed=seed)
        self.episode_return = 0.0
        self.collected_at = np.full(self.env.config.targets, -1)
        return self._frame({})

    def step(self, actions: Mapping[str, np.ndarray]) -> Frame:
        """Apply the velocities (by action name, clipped to the speeds) and return the next frame."""
        n = self.names
        applied = {QUADROTOR: np.asarray(actions.get(n.drone_action, np.zeros(2)), dtype=float),
                   GROUND: np.asarray(actions.get(n.ground_action, np.zeros(2)), dtype=float)}
        space = self.env.action_space
        applied = {a: np.clip(v, space(a).low, space(a).high) for a, v in applied.items()}
        reward, _, _, _ = self.env.advance(applied)
        self.episode_return += float(reward)
        newly = (self.env.collected & (self.collected_at < 0))
        self.collected_at[newly] = self.env.steps
        return self._frame({n.drone_action: applied[QUADROTOR], n.ground_action: applied[GROUND]})

    @property
    def done(self) -> bool:
        """Whether the episode has ended."""
        return self.env.finished

    def _frame(self, actions) -> Frame:
        r, n = self.env.readings, self.names
        z = {"drone_position": r["drone_position"], "map_seen": r["grid_seen"], "map_values": r["grid_values"],
             "ground_position": r["ground_position"], "collected": r["collected"]}
        for i, v in r["sightings"].items():
            z[f"{n.targets[i]}_sighting"] = v
        for i, v in r["lidar_targets"].items():
            z[f"lidar_{n.targets[i]}"] = v
        for k, v in r["obstacle_sightings"].items():
            z[f"{n.obstacles[k]}_sighting"] = v
        truth = self.env.ground_truth()
        self.frame = Frame(self.env.steps, self.env.steps * self.env.config.dt, z, actions, truth)
        return self.frame
