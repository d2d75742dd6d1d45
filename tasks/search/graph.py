"""The search task's AICON graph (appendix F, fig. ``aicon_graph_cs``), from the shared sub-builders.

* quadrotor: self-localisation (:func:`add_localisation`), occupancy mapping with the
  "minimise map uncertainty" goal (:func:`add_occupancy_mapping`), a drone-side world
  estimate of each target from its sightings (:func:`add_cross_robot_targets`);
* ground robot: self-localisation, a robot-frame estimate of each target tied to the drone's
  (:func:`add_abs2rel_framing`), LiDAR fixes of targets it sees (:func:`add_lidar_fixes`), one
  "fixed distance to target" goal per target (:func:`add_fixed_distance_goals`), gated by the
  collection record ``collected`` (``M`` flags the ground robot's gripper reports).
* obstacles (optional, Q4): each enters as drone-side and relative estimators built by the same
  sub-builders plus a "keep clear" goal; nothing else changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from wtfg.factors import DirectMeasurement
from wtfg.tasks.planar import builders
from wtfg.tasks.search.config import GraphConfig, SearchConfig  # noqa: F401  (GraphConfig re-exported)
from wtfg.tasks.search.layout import layout_std

from wtfg.components import Goal, RecursiveEstimator, Sensor
from wtfg.graph import Graph

DRONE_ACTION, GROUND_ACTION = "drone_velocity", "ground_velocity"
MAP_GOAL = "minimise_map_uncertainty"
WALL_MARGIN = 0.02
"""[m] With ``GraphConfig.walls``: a move that ends less than this beyond a wall keeps its variance
(several stds of the position estimates, 3 mm with half the readings dropped): from an estimate that
close the robot may not have reached the wall (``wtfg.factors.Velocity``'s ``margin``)."""


@dataclass(frozen=True)
class SearchNames:
    """The names the policies and the driver need."""

    targets: tuple[str, ...]
    relatives: tuple[str, ...]
    goals: tuple[str, ...]
    obstacles: tuple[str, ...] = ()
    obstacle_relatives: tuple[str, ...] = ()
    clearance_goals: tuple[str, ...] = ()
    occupancy: tuple[str, ...] = ()
    drone: str = "drone"
    ground: str = "ground"
    map_goal: str = MAP_GOAL
    drone_action: str = DRONE_ACTION
    ground_action: str = GROUND_ACTION


def _not_collected(belief, k: int) -> torch.Tensor:
    return belief.mean[k] < 0.5  # a bool tensor, not a Python bool: vmappable (wtfg.batched)


def build_search_graph(env: SearchConfig | None = None, config: GraphConfig | None = None
                       ) -> tuple[Graph, SearchNames]:
    """The search graph for ``env.targets`` targets and ``env.obstacles`` obstacles (a builder)."""
    env, config = env or SearchConfig(), config or GraphConfig()
    env.check()
    g = Graph()
    targets = [f"target_{i}" for i in range(env.targets)]
    cc = config.cross_covariances
    spread = layout_std(env) if config.layout_priors else {"quadrotor": 1.0, "ground": 1.0, "target": 1.0,
                                                           "relative": 2.0}
    walls = ({"drone": (-1.0, 1.0), "ground": (-1.0 + env.ground_radius, 1.0 - env.ground_radius)} if config.walls
             else {"drone": None, "ground": None})
    builders.add_localisation(g, "drone", action=DRONE_ACTION, sensor="drone_position", dt=env.dt,
                              speed=env.drone_speed, sensor_std=env.sensor_noise, start_std=spread["quadrotor"],
                              process_std=config.drone_process_std, cross_covariances=cc, bounds=walls["drone"],
                              margin=WALL_MARGIN)
    mapping = builders.add_occupancy_mapping(g, position="drone", action=DRONE_ACTION, dt=env.dt, low=-1.0, high=1.0,
                                   size=env.grid, reach=env.drone_radius, goal=MAP_GOAL)
    builders.add_cross_robot_targets(g, targets, observer="drone", sighting_std=env.sensor_noise,
                                     prior_std=spread["target"], process_std=config.target_process_std,
                                     cross_covariances=cc)
    builders.add_localisation(g, "ground", action=GROUND_ACTION, sensor="ground_position", dt=env.dt,
                              speed=env.ground_speed, sensor_std=env.ground_noise, start_std=spread["ground"],
                              process_std=config.ground_process_std, cross_covariances=cc, bounds=walls["ground"],
                              margin=WALL_MARGIN)
    rel = builders.add_abs2rel_framing(g, targets, robot="ground", action=GROUND_ACTION, dt=env.dt, prefix="rel",
                                       prior_std=spread["relative"], process_std=config.relative_process_std,
                                       cross_covariances=cc)
    builders.add_lidar_fixes(g, rel, std=config.lidar_std, prefix="lidar", bias_std=config.lidar_bias_std,
                             bias_steps=config.lidar_bias_steps,
                             bias_radial_std=config.lidar_bias_radial_std, radial_offset=config.lidar_radial_offset,
                             cross_covariances=cc)
    M = env.targets
    g.add(
        Sensor("collected", M, 1e-4),
        RecursiveEstimator("collected_record", M, ([0.0] * M, [0.01] * M), process_noise=0.25),
        DirectMeasurement("collected_fix", "collected_record", "collected", M),
    )
    goals = builders.add_fixed_distance_goals(g, rel, distance=config.approach_distance, eps=config.goal_eps,
                                              seen_std=config.seen_std, gate=("collected_record", _not_collected))
    obstacles = [f"obstacle_{k}" for k in range(env.obstacles)]
    orel, clear = {}, {}
    if obstacles:
        builders.add_cross_robot_targets(g, obstacles, observer="drone", sighting_std=env.sensor_noise)
        orel = builders.add_abs2rel_framing(g, obstacles, robot="ground", action=GROUND_ACTION, dt=env.dt,
                                            prefix="rel")
        cost = builders.clearance_cost(config.clearance)
        for o, r in orel.items():
            clear[o] = f"keep_clear_{o}"
            g.add(Goal(clear[o], (r, o), cost,
                       lambda rel_, world, s=config.seen_std: float(torch.diagonal(world.cov).max()) ** 0.5 < s))
    names = SearchNames(
        tuple(targets), tuple(rel[t] for t in targets), tuple(goals[t] for t in targets),
        tuple(obstacles), tuple(orel[o] for o in obstacles), tuple(clear[o] for o in obstacles),
        occupancy=mapping["occupancy"],
    )
    return g, names
