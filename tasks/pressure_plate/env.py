"""The pressure-plate environment (paper appendix D.3): two rooms, a door held open by plates.

A PettingZoo ``ParallelEnv`` on pymunk (the 2-D tasks' shared :class:`PlanarWorld`, LiDAR and
grid sensor, :mod:`wtfg.tasks.planar`). Agents ``robot_0 … robot_{N-1}`` (colliding discs,
radius 0.1 m, holonomic, 12-ray LiDAR of range 0.6 m whose hit IDs tell the two plates from
walls) and ``quadrotor`` (non-colliding, a ``G × G`` grid sensor over the arena and plate
sightings within 1 m).

The door (a solid segment across the gap, see :mod:`wtfg.tasks.pressure_plate.layout`) is open
exactly while some ground robot's centre lies on either plate (within ``plate_radius``),
re-evaluated after every physics step. The episode terminates when all robots are within
``goal_reach`` of the goal centre, and is truncated after ``max_steps``. Rewards and the stage
machine: :mod:`wtfg.tasks.pressure_plate.stage`.
"""

from __future__ import annotations

import numpy as np
from pettingzoo import ParallelEnv
from wtfg.tasks.planar.grid import GridSpec, grid_reading, occupancy_of
from wtfg.tasks.planar.lidar import Lidar
from wtfg.tasks.planar.world import Arena, PlanarWorld, checked_velocities
from wtfg.tasks.pressure_plate.config import PressurePlateConfig  # noqa: F401  (re-exported: the env's options)
from wtfg.tasks.pressure_plate.layout import HIGH, LOW, Layout, on_right, sample_layout
from wtfg.tasks.pressure_plate.stage import (
    STAGES,
    UNLIMITED,
    StageMachine,
    StepFacts,
    pressing,
    robots_at_goal,
    team_reward,
)

QUADROTOR = "quadrotor"
PLATES = ("plate_left", "plate_right")


def robot_agent(i: int) -> str:
    """The PettingZoo name of ground robot ``i``."""
    return f"robot_{i}"


class PressurePlateEnv(ParallelEnv):
    """The pressure-plate task as a PettingZoo ``ParallelEnv``.

    Observations (flat ``float32`` boxes, appendix D.3): a ground robot sees its position and
    velocity, the door's and the goal's positions and its LiDAR (distances, then hit IDs: 1 the
    left plate, 2 the right plate, 0 a wall, obstacle or nothing); the quadrotor sees its position
    and velocity, every ground robot's position, the door's position and open flag, the goal's
    position and the grid it has charted (0.5 unexplored, 0 free, 1 a plate or obstacle).

    Agents never leave an episode early: a robot that reaches the goal zone stays an agent (it may
    still move, and its goal reward is paid once); every agent is in every step's dicts until the
    episode terminates or is truncated, when all of them finish on the same step.

    Infos: string keys, fixed-shape arrays (what ``torchrl``'s ``PettingZooWrapper`` stacks into
    specs; the same keys and shapes at reset and at every step, fresh arrays each time). Every
    agent's holds ``stage`` (``()`` int, the stage machine's stage after the step, 0 to 3); beside
    it the raw sensor readings the AICON graph's sensors take, a variable set as an ``(n, 2)``
    array and its boolean ``(n,)`` ``_mask`` (rows where the mask is off are zero; plates in the
    order ``plate_left``, ``plate_right``); ``K`` obstacles, ``G²`` cells:

    * ``robot_i``: ``position`` ``(2,)`` (its noisy position reading), ``lidar_plates`` ``(2, 2)``
      with ``lidar_plates_mask`` (the plates its LiDAR fixes, as offsets from the robot);
    * ``quadrotor``: ``drone_position`` ``(2,)``, ``grid_seen`` / ``grid_values`` ``(G²,)``,
      ``plate_sightings`` ``(2, 2)`` with ``plate_sightings_mask`` (the plates in view),
      ``obstacle_sightings`` ``(K, 2)`` with ``obstacle_sightings_mask``, ``door_sighting`` and
      ``goal_sighting`` ``(2,)``, ``door_open`` ``()`` (0/1).

    :attr:`readings` holds the same readings with the variable sets as dicts (by plate name, by
    obstacle index) and the robots' readings as lists (what
    :class:`wtfg.tasks.pressure_plate.driver.PressurePlateDriver` feeds the graph).

    Global state (:meth:`state`, :attr:`state_space`, for a centralised critic, e.g. MAPPO's): a
    flat ``float32`` vector, in this order:

    * every agent's observation, in :attr:`possible_agents` order (``robot_0 … robot_{N-1}``, then
      ``quadrotor``): the team's joint view, so the critic is at least as informed as any actor;
    * the true plate centres ``plate_left``, ``plate_right`` ``(2,)`` each, the door's centre
      ``(2,)`` and open flag (0/1), the goal's centre ``(2,)``;
    * the stage one-hot ``(4,)`` (stages 0 to 3);
    * the stage machine's memory the coming rewards and transitions depend on: the left-plate robot
      one-hot ``(N,)`` (all 0 before ``0 → 1``), whether the right plate has been pressed during
      stage 1 (0/1), which robots have already had their goal reward ``(N,)`` (0/1), and the share
      of the current stage's plate-holding budget still payable (``max(0, 1 - held / hold_steps)``;
      1 with the unlimited ``hold_steps = -1``, 0 from stage 2 on, when no plate pays);
    * the true obstacle centres ``(K, 2)`` row by row;
    * the elapsed fraction of the episode ``steps / max_steps`` (the truncation made predictable).

    Robots see the plates only through their LiDAR and the quadrotor through its sensing radius,
    so the plate centres are privileged; the rest after the observations is what the return
    depends on but no observation carries. Its length is :meth:`state_size`.
    """

    metadata = {"name": "wtfg_pressure_plate_v0", "render_modes": []}

    def __init__(self, config: PressurePlateConfig | None = None):
        from gymnasium import spaces

        config = config or PressurePlateConfig()
        config.check()
        self.config = c = config
        self.arena = Arena(LOW, HIGH)
        self.spec = GridSpec(LOW, HIGH, c.grid)
        self.lidar = Lidar(c.lidar_rays, c.lidar_range)
        self.robot_agents = [robot_agent(i) for i in range(c.robots)]
        self.possible_agents = self.robot_agents + [QUADROTOR]
        self.agents: list[str] = []
        n = c.lidar_rays
        self._obs_spaces = {a: spaces.Box(-np.inf, np.inf, (8 + 2 * n,), np.float32) for a in self.robot_agents}
        self._obs_spaces[QUADROTOR] = spaces.Box(-np.inf, np.inf, (4 + 2 * c.robots + 5 + self.spec.cells,),
                                                 np.float32)
        self._act_spaces = {a: spaces.Box(-c.ground_speed, c.ground_speed, (2,), np.float64)
                            for a in self.robot_agents}
        self._act_spaces[QUADROTOR] = spaces.Box(-c.drone_speed, c.drone_speed, (2,), np.float64)
        self.stages = StageMachine(c.robots)
        self.state_space = spaces.Box(-np.inf, np.inf, (self.state_size(),), np.float32)
        self._rng = np.random.default_rng(0)

    def observation_space(self, agent: str):
        """The agent's flat ``float32`` observation box."""
        return self._obs_spaces[agent]

    def action_space(self, agent: str):
        """The agent's velocity box ``[-speed, speed]²`` [m/s]."""
        return self._act_spaces[agent]

    def state_size(self) -> int:
        """Length of :meth:`state`: the observations, 16 world entries, ``2 N`` robot flags, ``2 K`` obstacle ones."""
        c = self.config
        obs = sum(self._obs_spaces[a].shape[0] for a in self.possible_agents)
        return obs + 4 + 3 + 2 + (STAGES + 1) + 2 * c.robots + 2 + 2 * c.obstacles + 1

    def state(self) -> np.ndarray:
        """The global state (see the class docstring): a fresh ``float32`` ``(state_size(),)`` vector.

        Defined from :meth:`reset` on, also once the episode is over (the final state).
        """
        if not hasattr(self, "world"):
            raise RuntimeError("no state before the first reset()")
        c, lay, sm = self.config, self.layout, self.stages
        obs = self._all_observations()
        stage = np.zeros(STAGES + 1)
        stage[sm.stage] = 1.0
        left_robot = np.zeros(c.robots)
        if sm.left_robot is not None:
            left_robot[sm.left_robot] = 1.0
        if sm.stage >= 2:
            budget = 0.0
        elif c.hold_steps == UNLIMITED:
            budget = 1.0
        else:
            budget = max(0.0, 1.0 - self.held[sm.stage] / c.hold_steps) if c.hold_steps > 0 else 0.0
        # sm._right_pressed: the stage machine's own 1 → 2 memory (stage.py offers no public view of it)
        s = np.concatenate([*(obs[a] for a in self.possible_agents), lay.plate_left, lay.plate_right,
                            [0.0, c.door_y, float(self.door_open)], lay.goal, stage, left_robot,
                            [float(sm._right_pressed)], self.reached, [budget], lay.obstacles.ravel(),
                            [self.steps / c.max_steps]])
        return s.astype(np.float32)

    # -- episode ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode (same seed, same layout, same noise). Returns ``(observations, infos)``."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        c = self.config
        self.layout: Layout = sample_layout(c, self._rng)
        self.world = w = PlanarWorld(self.arena, c.dt)
        t, h = c.wall_thickness / 2, c.door_width / 2
        w.add_segment((0.0, LOW - 0.25), (0.0, c.door_y - h - t), radius=t)  # end caps flush with the gap
        w.add_segment((0.0, c.door_y + h + t), (0.0, HIGH + 0.25), radius=t)
        self._door_ends = ((0.0, c.door_y - h + t), (0.0, c.door_y + h - t))
        self._door_shape = None
        for o in self.layout.obstacles:
            w.add_obstacle(o, c.obstacle_radius)
        for name, p in zip(PLATES, (self.layout.plate_left, self.layout.plate_right)):
            w.add_marker(name, p, c.plate_radius)
        self._marker_ids = {name: k for k, name in enumerate(PLATES)}
        for a, p in zip(self.robot_agents, self.layout.robots):
            w.add_robot(a, p, c.ground_radius)
        w.add_flyer(QUADROTOR, self.layout.quadrotor)
        self.steps = 0
        self.stages.reset()
        self.held = [0] * STAGES  # steps of each stage (0, 1, 2) with the stage's plate pressed
        self.reached = np.zeros(c.robots, dtype=bool)
        self.charted = np.full(self.spec.cells, 0.5)
        self._static_occupancy = occupancy_of(
            self.spec, [(p, c.plate_radius) for p in (self.layout.plate_left, self.layout.plate_right)]
            + [(o, c.obstacle_radius) for o in self.layout.obstacles])
        self.agents = list(self.possible_agents)
        self._set_door(self._facts().on_left.any() or self._facts().on_right_plate.any())
        self._sense()
        return self._observations(), self._infos()

    def step(self, actions: dict):
        """Apply every velocity; returns ``(observations, rewards, terminations, truncations, infos)``."""
        if not self.agents:
            raise RuntimeError("the episode is over: call reset() before step()")
        c = self.config
        v = checked_velocities(actions, self.possible_agents, self._act_spaces)
        stage = self.stages.stage
        self.world.step(v)
        self.steps += 1
        facts = self._facts()
        self._set_door(bool(facts.on_left.any() or facts.on_right_plate.any()))
        newly = facts.at_goal & ~self.reached
        self.reached |= facts.at_goal
        self.stages.update(facts, self.steps)
        reward = team_reward(stage, facts, int(newly.sum()), c.hold_steps, self.held[stage])
        if pressing(stage, facts.on_left, facts.on_right_plate):
            self.held[stage] += 1
        self._sense()
        done = bool(facts.at_goal.all())
        truncated = not done and self.steps >= c.max_steps
        obs, infos = self._observations(), self._infos()
        rewards = {a: reward for a in self.agents}
        terms = {a: done for a in self.agents}
        truncs = {a: truncated for a in self.agents}
        if done or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    @property
    def finished(self) -> bool:
        """Whether the episode has ended."""
        return not self.agents

    @property
    def door_open(self) -> bool:
        """Whether the door gap is open now."""
        return self._door_shape is None

    # -- internals --------------------------------------------------------------------------

    def robot_positions(self) -> np.ndarray:
        """``(N, 2)`` true ground-robot positions."""
        return np.array([self.world.position(a) for a in self.robot_agents])

    def all_at_goal(self) -> bool:
        """Whether every ground robot is in the goal zone now (the episode's termination and success)."""
        return bool(robots_at_goal(self.robot_positions(), self.layout.goal, self.config.goal_reach).all())

    def _facts(self) -> StepFacts:
        c, lay = self.config, self.layout
        p = self.robot_positions()
        on_l = np.linalg.norm(p - lay.plate_left, axis=1) <= c.plate_radius
        on_r = np.linalg.norm(p - lay.plate_right, axis=1) <= c.plate_radius
        at_goal = robots_at_goal(p, lay.goal, c.goal_reach)
        return StepFacts(on_l, on_r, on_right(p), at_goal)

    def _set_door(self, open_: bool) -> None:
        if open_ and self._door_shape is not None:
            self.world.space.remove(self._door_shape)
            self._door_shape = None
        elif not open_ and self._door_shape is None:
            self._door_shape = self.world.add_segment(*self._door_ends, radius=self.config.wall_thickness / 2)

    def _sense(self) -> None:
        c, rng, lay = self.config, self._rng, self.layout
        quad = self.world.position(QUADROTOR)
        seen, values = grid_reading(self.spec, quad, c.drone_radius, self._static_occupancy, rng)
        self.charted = np.where(seen > 0, values, self.charted)
        plates = np.stack([lay.plate_left, lay.plate_right])
        rel = plates - quad
        in_view = (rel**2).sum(1) <= c.drone_radius**2
        sightings = {PLATES[k]: rel[k] + rng.normal(0.0, c.sensor_noise, 2) for k in np.flatnonzero(in_view)}
        orel = lay.obstacles - quad
        obstacle_sightings = {k: orel[k] + rng.normal(0.0, c.sensor_noise, 2)
                              for k in np.flatnonzero((orel**2).sum(1) <= c.drone_radius**2)}
        door = np.array([0.0, c.door_y])
        readings = {
            "drone_position": quad + rng.normal(0.0, c.sensor_noise, 2),
            "grid_seen": seen, "grid_values": values,
            "plate_sightings": sightings, "obstacle_sightings": obstacle_sightings,
            "door_sighting": door - quad + rng.normal(0.0, c.sensor_noise, 2),
            "goal_sighting": lay.goal - quad + rng.normal(0.0, c.sensor_noise, 2),
            "door_open": float(self.door_open),
        }
        self.scans = []
        positions, lidar = [], []
        for a in self.robot_agents:
            p = self.world.position(a)
            scan = self.lidar.scan(self.world, p, self._marker_ids)
            self.scans.append(scan)
            fixes = {}
            for k in np.unique(scan.hits[scan.hits >= 0]):
                rays = np.flatnonzero((scan.hits == k) & (scan.distances > 1e-6))  # from on top: no fix
                if len(rays) == 0:
                    continue
                j = rays[np.argmin(scan.distances[rays])]
                d = scan.distances[j] + c.plate_radius  # the ray meets the rim; the centre lies one radius on
                fixes[PLATES[int(k)]] = d * np.array([np.cos(scan.angles[j]), np.sin(scan.angles[j])])
            positions.append(p + rng.normal(0.0, c.ground_noise, 2))
            lidar.append(fixes)
        readings["robot_positions"] = positions
        readings["lidar_plates"] = lidar
        self._readings = readings

    def observations(self) -> dict[str, np.ndarray]:
        """Every agent's current flat observation (what ``reset`` and ``step`` return, by agent)."""
        return self._all_observations()

    def _observations(self) -> dict[str, np.ndarray]:
        obs = self._all_observations()
        return {a: obs[a] for a in self.agents}

    def _all_observations(self) -> dict[str, np.ndarray]:
        c, lay = self.config, self.layout
        door = np.array([0.0, c.door_y])
        obs = {}
        for a, scan in zip(self.robot_agents, self.scans):
            obs[a] = np.concatenate([self.world.position(a), self.world.velocity(a), door, lay.goal,
                                     scan.distances, scan.hits + 1.0]).astype(np.float32)
        quad = self.world.position(QUADROTOR)
        obs[QUADROTOR] = np.concatenate([quad, self.world.velocity(QUADROTOR), self.robot_positions().ravel(), door,
                                         [float(self.door_open)], lay.goal, self.charted]).astype(np.float32)
        return obs

    def _infos(self) -> dict[str, dict[str, np.ndarray]]:
        """Fresh fixed-shape arrays under string keys (see the class docstring)."""
        r, c = self._readings, self.config

        def masked(readings: dict, keys) -> tuple[np.ndarray, np.ndarray]:
            values, mask = np.zeros((len(keys), 2)), np.zeros(len(keys), dtype=bool)
            for i, k in enumerate(keys):
                if k in readings:
                    values[i], mask[i] = readings[k], True
            return values, mask

        stage = np.asarray(self.stages.stage, dtype=np.int64)
        infos = {}
        for a, p, fixes in zip(self.robot_agents, r["robot_positions"], r["lidar_plates"]):
            lidar, lidar_mask = masked(fixes, PLATES)
            infos[a] = {"stage": stage.copy(), "position": p.copy(), "lidar_plates": lidar,
                        "lidar_plates_mask": lidar_mask}
        plates, plates_mask = masked(r["plate_sightings"], PLATES)
        obstacles, obstacles_mask = masked(r["obstacle_sightings"], range(c.obstacles))
        infos[QUADROTOR] = {"stage": stage.copy(), "drone_position": r["drone_position"].copy(),
                            "grid_seen": r["grid_seen"].copy(), "grid_values": r["grid_values"].copy(),
                            "plate_sightings": plates, "plate_sightings_mask": plates_mask,
                            "obstacle_sightings": obstacles, "obstacle_sightings_mask": obstacles_mask,
                            "door_sighting": r["door_sighting"].copy(), "goal_sighting": r["goal_sighting"].copy(),
                            "door_open": np.asarray(r["door_open"], dtype=np.float64)}
        return {a: infos[a] for a in self.agents}

    def ground_truth(self) -> dict[str, np.ndarray]:
        """True positions (robots, quadrotor, plates, goal, door, obstacles), door state and stage."""
        lay = self.layout
        return {
            "robots": self.robot_positions(), "quadrotor": self.world.position(QUADROTOR),
            "plate_left": lay.plate_left.copy(), "plate_right": lay.plate_right.copy(), "goal": lay.goal.copy(),
            "door": np.array([0.0, self.config.door_y]), "obstacles": lay.obstacles.copy(),
            "door_open": float(self.door_open), "stage": float(self.stages.stage),
        }

    @property
    def readings(self) -> dict:
        """The latest raw sensor readings (every robot)."""
        return self._readings
