"""The search environment (paper appendix D.1): a quadrotor charts, a ground robot collects.

A PettingZoo ``ParallelEnv`` with two agents on pymunk:

* ``quadrotor`` — non-colliding, holonomic, radius 0.05 m; a downward grid sensor
  (:mod:`wtfg.tasks.planar.grid`) sees the cells within ``drone_radius`` and sights the targets
  in that radius (their offset from the quadrotor, with Gaussian noise ``sensor_noise``);
  its position sensor has the same noise, which it observes as a scalar.
* ``ground_robot`` — a colliding disc, radius 0.1 m, with a 12-ray LiDAR of range 0.3 m
  (:mod:`wtfg.tasks.planar.lidar`); the only one that can collect a target, by touching it.

Actions: a velocity ``(2,)`` [m/s] per agent, clipped to its speed. Reward (shared):
``+10`` per target collected, ``+100`` when all are, ``-0.1`` per step, plus optional potential
shaping ``c (Φ' - Φ)`` with ``Φ = -`` the length of the shortest path from the ground robot through
the discovered, uncollected targets (brute-force TSP). The episode terminates when every target
is collected and is truncated after ``max_steps``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pettingzoo import ParallelEnv
from wtfg.tasks.planar.grid import GridSpec, grid_reading, occupancy_of
from wtfg.tasks.planar.lidar import Lidar
from wtfg.tasks.planar.world import Arena, PlanarWorld, checked_velocities
from wtfg.tasks.search.config import SearchConfig  # noqa: F401  (re-exported: the env's options)
from wtfg.tasks.search.layout import place_points, placement_boxes

QUADROTOR, GROUND = "quadrotor", "ground_robot"


@dataclass(frozen=True)
class Layout:
    """Where everything starts: ``targets`` ``(M, 2)``, ``obstacles`` ``(K, 2)``, robot starts ``(2,)``."""

    targets: np.ndarray
    obstacles: np.ndarray
    ground: np.ndarray
    quadrotor: np.ndarray


def sample_layout(config: SearchConfig, rng: np.random.Generator) -> Layout:
    """Targets and the ground robot ``separation`` apart; obstacles with room for the robot around them.

    Obstacles keep ``2·r_robot`` of free space from the walls, from each other, from the targets
    and from the robot's start, so the free space stays connected and every target reachable.
    """
    c = config
    arena = Arena()
    (low, high), quad_box = placement_boxes(c)
    pts = place_points(rng, c.targets + 1, low, high, max(c.separation, c.collect_distance
                       + 0.03), what=f"points (--targets {c.targets} and the ground robot)")
    ground, targets = pts[0], pts[1:]
    gap = 2 * c.ground_radius + 0.02
    clear = [(t, c.obstacle_radius + gap + c.target_radius) for t in targets]
    clear.append((ground, c.obstacle_radius + c.ground_radius + 0.05))
    wall = c.obstacle_radius + gap
    obstacles = place_points(rng, c.obstacles, arena.low + wall, arena.high - wall, 2 * c.obstacle_radius + gap,
                             clear, what="obstacles")
    quad = rng.uniform(*quad_box, size=2)
    return Layout(targets, obstacles, ground, quad)


class SearchEnv(ParallelEnv):
    """The search task as a PettingZoo ``ParallelEnv`` (agents ``quadrotor`` and ``ground_robot``).

    Observations (flat ``float32`` boxes, appendix D.1): the quadrotor sees its position and
    velocity, the ground robot's position, the occupancy grid it has charted (0.5 unexplored,
    0 free, 1 occupied), the grid of discovered, uncollected targets, and the sensor noise;
    the ground robot sees its position and velocity, the LiDAR distances and the hit target IDs
    (index + 1, 0 for none).

    Infos: string keys, fixed-shape arrays (what ``torchrl``'s ``PettingZooWrapper`` stacks into
    specs; the same keys at reset and at every step). They carry the raw sensor readings that the
    AICON graph's sensors take, the variable sets as an ``(N, 2)`` array and its boolean ``(N,)``
    ``_mask`` (rows where the mask is off are zero); ``M`` targets, ``K`` obstacles, ``G²`` cells:

    * ``quadrotor``: ``drone_position`` ``(2,)``, ``grid_seen`` / ``grid_values`` ``(G²,)``,
      ``sightings`` ``(M, 2)`` with ``sightings_mask`` (the targets in view), ``obstacle_sightings``
      ``(K, 2)`` with ``obstacle_sightings_mask``;
    * ``ground_robot``: ``ground_position`` ``(2,)``, ``lidar_targets`` ``(M, 2)`` with
      ``lidar_targets_mask``, ``collected`` ``(M,)`` (0/1), ``collected_now`` ``(M,)`` bool (the
      targets collected by this step; all ``False`` at reset).

    :attr:`readings` holds the same readings with the variable sets as ``{index: offset}`` dicts
    (what :class:`wtfg.tasks.search.driver.SearchDriver` feeds the graph).

    Global state (:meth:`state`, :attr:`state_space`, for a centralised critic, e.g. MAPPO's): a
    flat ``float32`` vector, in this order: the quadrotor's observation, the ground robot's
    observation, the true target positions ``(M, 2)`` row by row, the collected and the discovered
    flags ``(M,)`` each (0/1), the true obstacle positions ``(K, 2)``, and the elapsed fraction of
    the episode ``steps / max_steps``. The two observations give the critic the team's joint
    belief (the charted map, the discovered targets, the LiDAR), so it is at least as informed as
    either actor; the privileged rest is what the return depends on but no robot sees (where the
    undiscovered targets lie, which are done, the obstacles), and the time fraction makes the
    truncation at ``max_steps`` predictable. Its length is :meth:`state_size`.
    """

    metadata = {"name": "wtfg_search_v0", "render_modes": []}

    def __init__(self, config: SearchConfig | None = None):
        from gymnasium import spaces

        config = config or SearchConfig()
        config.check()
        self.config = config
        self.arena = Arena()
        self.spec = GridSpec(self.arena.low, self.arena.high, config.grid)
        self.lidar = Lidar(config.lidar_rays, config.lidar_range)
        self.possible_agents = [QUADROTOR, GROUND]
        self.agents: list[str] = []
        G2, n = self.spec.cells, config.lidar_rays
        self._obs_spaces = {
            QUADROTOR: spaces.Box(-np.inf, np.inf, (6 + 2 * G2 + 1,), np.float32),
            GROUND: spaces.Box(-np.inf, np.inf, (4 + 2 * n,), np.float32),
        }
        self._act_spaces = {
            QUADROTOR: spaces.Box(-config.drone_speed, config.drone_speed, (2,), np.float64),
            GROUND: spaces.Box(-config.ground_speed, config.ground_speed, (2,), np.float64),
        }
        self.state_space = spaces.Box(-np.inf, np.inf, (self.state_size(),), np.float32)
        self._rng = np.random.default_rng(0)

    def observation_space(self, agent: str):
        """The agent's flat ``float32`` observation box."""
        return self._obs_spaces[agent]

    def action_space(self, agent: str):
        """The agent's velocity box ``[-speed, speed]²`` [m/s]."""
        return self._act_spaces[agent]

    def state_size(self) -> int:
        """Length of :meth:`state`: both observations, ``4 M`` target entries, ``2 K`` obstacle entries, 1."""
        c = self.config
        obs = sum(self._obs_spaces[a].shape[0] for a in self.possible_agents)
        return obs + 4 * c.targets + 2 * c.obstacles + 1

    def state(self) -> np.ndarray:
        """The global state (see the class docstring): a fresh ``float32`` ``(state_size(),)`` vector.

        Defined from :meth:`reset` on, also once the episode is over (the final state).
        """
        if not hasattr(self, "world"):
            raise RuntimeError("no state before the first reset()")
        obs = self._all_observations()
        s = np.concatenate([obs[QUADROTOR], obs[GROUND], self.layout.targets.ravel(), self.collected,
                            self.discovered, self.layout.obstacles.ravel(), [self.steps / self.config.max_steps]])
        return s.astype(np.float32)

    # -- episode ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode (same seed, same layout, same noise). Returns ``(observations, infos)``."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        c = self.config
        self.layout = layout = sample_layout(c, self._rng)
        self.world = PlanarWorld(self.arena, c.dt)
        for o in layout.obstacles:
            self.world.add_obstacle(o, c.obstacle_radius)
        self._target_shapes = [self.world.add_marker(f"target_{i}", t, c.target_radius)
                               for i, t in enumerate(layout.targets)]
        self._marker_ids = {f"target_{i}": i for i in range(c.targets)}
        self.world.add_robot(GROUND, layout.ground, c.ground_radius)
        self.world.add_flyer(QUADROTOR, layout.quadrotor)
        self.collected = np.zeros(c.targets, dtype=bool)
        self.discovered = np.zeros(c.targets, dtype=bool)
        self.charted = np.full(self.spec.cells, 0.5)
        self.steps = 0
        self.agents = list(self.possible_agents)
        self._static_occupancy = occupancy_of(self.spec, [(o, c.obstacle_radius) for o in layout.obstacles])
        self._occupancy = None  # (collected flags, occupancy) of this layout, filled by occupancy()
        self._sense()
        self._potential = self._tsp_potential()
        return self._observations(), self._infos()

    def step(self, actions: dict):
        """Apply both velocities; returns ``(observations, rewards, terminations, truncations, infos)``."""
        agents = list(self.agents)
        reward, done, truncated, new = self.advance(actions)
        obs, infos = self._observations(agents), self._infos(new, agents)
        return (obs, {a: reward for a in agents}, {a: done for a in agents}, {a: truncated for a in agents}, infos)

    def advance(self, actions: dict) -> tuple[float, bool, bool, list[int]]:
        """:meth:`step` without the PettingZoo dictionaries (what a driver reading :attr:`readings` needs):
        returns ``(team reward, all collected, truncated, the targets collected now)``."""
        if not self.agents:
            raise RuntimeError("the episode is over: call reset() before step()")
        c = self.config
        v = checked_velocities(actions, self.possible_agents, self._act_spaces)
        self.world.step(v)
        self.steps += 1
        new = self._collect()
        self._sense()
        reward = 10.0 * len(new) - 0.1
        done = bool(self.collected.all())
        if done:
            reward += 100.0
        if c.shaping > 0:
            phi = self._tsp_potential()
            reward += c.shaping * (phi - self._potential)
            self._potential = phi
        truncated = not done and self.steps >= c.max_steps
        if done or truncated:
            self.agents = []
        return reward, done, truncated, new

    @property
    def finished(self) -> bool:
        """Whether the episode has ended (all collected or truncated)."""
        return not self.agents

    # -- internals --------------------------------------------------------------------------

    def _collect(self) -> list[int]:
        p = self.world.position(GROUND)
        d = np.linalg.norm(self.layout.targets - p, axis=1)
        new = [i for i in np.flatnonzero((d <= self.config.collect_distance + 1e-9) & ~self.collected)]
        for i in new:
            self.collected[i] = True
            self.world.remove_marker(self._target_shapes[i])
        return new

    def occupancy(self) -> np.ndarray:
        """``(G²,)`` true occupancy: obstacles and uncollected targets (recomputed when a target is collected)."""
        key = self.collected.tobytes()
        if self._occupancy is None or self._occupancy[0] != key:
            c = self.config
            live = [(t, c.target_radius) for t, k in zip(self.layout.targets, self.collected) if not k]
            self._occupancy = (key, np.maximum(self._static_occupancy, occupancy_of(self.spec, live)))
        return self._occupancy[1].copy()

    def _sense(self) -> None:
        c, rng = self.config, self._rng
        quad, ground = self.world.position(QUADROTOR), self.world.position(GROUND)
        seen, values = grid_reading(self.spec, quad, c.drone_radius, self.occupancy(), rng, c.grid_flip)
        self.charted = np.where(seen > 0, values, self.charted)
        rel = self.layout.targets - quad
        in_view = ((rel**2).sum(1) <= c.drone_radius**2) & ~self.collected
        self.discovered |= in_view
        sightings = {i: rel[i] + rng.normal(0.0, c.sensor_noise, 2) for i in np.flatnonzero(in_view)}
        orel = self.layout.obstacles - quad
        obstacle_sightings = {k: orel[k] + rng.normal(0.0, c.sensor_noise, 2)
                              for k in np.flatnonzero((orel**2).sum(1) <= c.drone_radius**2)}
        scan = self.lidar.scan(self.world, ground, self._marker_ids)
        lidar_targets = {}
        for i in np.unique(scan.hits[scan.hits >= 0]):
            k = np.flatnonzero(scan.hits == i)
            j = k[np.argmin(scan.distances[k])]
            d = scan.distances[j] + c.target_radius  # the ray meets the rim; the centre lies one radius on
            lidar_targets[int(i)] = d * np.array([np.cos(scan.angles[j]), np.sin(scan.angles[j])])
        self.scan = scan
        self._readings = {
            "drone_position": quad + rng.normal(0.0, c.sensor_noise, 2),
            "grid_seen": seen,
            "grid_values": values,
            "sightings": sightings,
            "obstacle_sightings": obstacle_sightings,
            "ground_position": ground + rng.normal(0.0, c.ground_noise, 2),
            "lidar_targets": lidar_targets,
            "collected": self.collected.astype(float),
        }

    def _tsp_potential(self) -> float:
        from wtfg.tasks.search.tsp import shortest_open_path

        todo = self.layout.targets[self.discovered & ~self.collected]
        if len(todo) == 0:
            return 0.0
        return -shortest_open_path(self.world.position(GROUND), todo)[1]

    def observations(self) -> dict[str, np.ndarray]:
        """Every robot's current flat observation (what ``reset`` and ``step`` return, by agent)."""
        return self._all_observations()

    def _observations(self, agents=None) -> dict[str, np.ndarray]:
        obs = self._all_observations()
        return {a: obs[a] for a in (self.agents if agents is None else agents)}

    def _all_observations(self) -> dict[str, np.ndarray]:
        c = self.config
        quad, ground = self.world.position(QUADROTOR), self.world.position(GROUND)
        target_grid = np.zeros(self.spec.cells)
        live = self.discovered & ~self.collected
        target_grid[self.spec.index_of(self.layout.targets[live])] = 1.0
        q = np.concatenate([quad, self.world.velocity(QUADROTOR), ground, self.charted, target_grid, [c.sensor_noise]])
        g = np.concatenate([ground, self.world.velocity(GROUND), self.scan.distances, self.scan.hits + 1.0])
        return {QUADROTOR: q.astype(np.float32), GROUND: g.astype(np.float32)}

    def _infos(self, collected_now=(), agents=None) -> dict[str, dict[str, np.ndarray]]:
        """Fresh fixed-shape arrays under string keys (see the class docstring); ``collected_now``: indices."""
        r, c = self._readings, self.config

        def masked(readings: dict, n: int) -> tuple[np.ndarray, np.ndarray]:
            values, mask = np.zeros((n, 2)), np.zeros(n, dtype=bool)
            for i, v in readings.items():
                values[i], mask[i] = v, True
            return values, mask

        sightings, sightings_mask = masked(r["sightings"], c.targets)
        obstacles, obstacles_mask = masked(r["obstacle_sightings"], c.obstacles)
        lidar, lidar_mask = masked(r["lidar_targets"], c.targets)
        now = np.zeros(c.targets, dtype=bool)
        now[list(collected_now)] = True
        quad = {"drone_position": r["drone_position"].copy(), "grid_seen": r["grid_seen"].copy(),
                "grid_values": r["grid_values"].copy(), "sightings": sightings, "sightings_mask": sightings_mask,
                "obstacle_sightings": obstacles, "obstacle_sightings_mask": obstacles_mask}
        ground = {"ground_position": r["ground_position"].copy(), "lidar_targets": lidar,
                  "lidar_targets_mask": lidar_mask, "collected": r["collected"].copy(), "collected_now": now}
        infos = {QUADROTOR: quad, GROUND: ground}
        return {a: infos[a] for a in (self.agents if agents is None else agents)}

    def ground_truth(self) -> dict[str, np.ndarray]:
        """True positions (robots, targets, obstacles) and the collected/discovered flags."""
        return {
            "quadrotor": self.world.position(QUADROTOR), "ground_robot": self.world.position(GROUND),
            "targets": self.layout.targets.copy(), "obstacles": self.layout.obstacles.copy(),
            "collected": self.collected.astype(float), "discovered": self.discovered.astype(float),
        }

    @property
    def readings(self) -> dict:
        """The latest raw sensor readings (both robots)."""
        return self._readings
