"""The learned task factor on the pressure plate: its view of the graph, the training env, the policy.

Every ground robot is a modulated robot: per step the modulator chooses which of its four goals
(left plate, right plate, door, goal) it follows and with what gain, ``v = clip(−κ ∇_a g)`` (plus
the keep-clear commands); the quadrotor keeps following its map goal. Inputs, per robot
(appendix B.1): a randomly permuted normalised identifier, its position estimate and last
velocity, and what the E.3 rule reads about the robot among its teammates (:data:`TEAM_FEATURES`:
its room, whether it is the robot of its room nearest that room's plate and by how much, whether
it or a teammate presses a plate, the fraction of teammates in the left room), all from the
graph's estimates; shared context: the door-state estimate, the drone's position estimate, the
fraction of the step budget used; per goal: the first two components of its gradient into the
robot's velocity (scaled by ``κ_base`` over the speed) and the robot-frame estimate of its
target, available while the goal is.

Without the team features the rule's "nearest to the plate among the robots of my room" and
"the door is held open by someone else" are comparisons across robots that the single attention
layer has to discover from positions alone; with them the oracle's choice is a function of one
robot's row and the context (see ``tests/test_pressure_plate_learning.py``).

:class:`PressurePlateModulatorEnv` is the task as :class:`wtfg.ppo.ModulatorEnv` (team sizes drawn
from ``robots`` per episode, the shared team reward for every robot, the E.3 oracle as
``expert()``, a 5-step warm-up); :class:`Modulated` runs a trained modulator as a policy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from wtfg.tasks.planar.control import clip_norm
from wtfg.tasks.planar.episodes import CountedWorlds, Worlds
from wtfg.tasks.pressure_plate.config import GraphConfig, PolicyConfig, PressurePlateConfig
from wtfg.tasks.pressure_plate.env import PressurePlateEnv
from wtfg.tasks.pressure_plate.expert import PressurePlateExpert
from wtfg.tasks.pressure_plate.policies import PressurePlatePolicy

from wtfg.modulator import Decision, ModulatorInput, PathModulator, robot_ids
from wtfg.rollouts import GraphModulatorEnv
from wtfg.task import lazy

TEAM_FEATURES = ("left_room", "nearest_left", "nearest_right", "left_margin", "right_margin", "pressing",
                 "teammate_pressing", "teammates_left")
"""The per-robot team features (after identifier, position and velocity), see :func:`team_features`."""
ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES = 5 + len(TEAM_FEATURES), 4, 4
WARMUP = 5
MARGIN = 1.0  # [m] the margins are clipped to ±MARGIN (and are MARGIN where the robot has no rival)


def modulator(kappa_base: float = PolicyConfig().ground_gain) -> PathModulator:
    """A fresh pressure-plate modulator."""
    return PathModulator(ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES, kappa_base=kappa_base)


def team_features(positions, plate_left, plate_right, plate_radius: float) -> np.ndarray:
    """``(N, len(TEAM_FEATURES))`` per robot, from position estimates ``(N, 2)`` and the plates' ``(2,)``.

    ``left_room`` is 1 left of the wall (``x <= 0``, the E.3 rule's split); ``nearest_left`` is 1
    for the left-room robot nearest the left plate (``nearest_right``: the right-room robot nearest
    the right plate); ``left_margin`` is how much farther the robot is from the left plate than
    the nearest other robot of the left room (``right_margin``: the right plate, the right room),
    clipped to ``±MARGIN`` and ``MARGIN`` where there is no such teammate or the robot is in the
    other room; ``pressing`` and ``teammate_pressing``: the robot, resp. some other robot, is
    within ``plate_radius`` of either plate; ``teammates_left``: the fraction of the other robots
    in the left room.
    """
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    n = len(p)
    right = p[:, 0] > 0.0
    dl, dr = np.linalg.norm(p - plate_left, axis=1), np.linalg.norm(p - plate_right, axis=1)
    on = (dl <= plate_radius) | (dr <= plate_radius)
    rows = np.zeros((n, len(TEAM_FEATURES)))
    for i in range(n):
        others = np.arange(n) != i
        row = [float(not right[i])]
        margins = []
        for mine, d in ((~right, dl), (right, dr)):
            rivals = others & mine
            if not mine[i]:
                row.append(0.0)
                margins.append(MARGIN)
            elif not rivals.any():
                row.append(1.0)
                margins.append(-MARGIN)
            else:
                m = d[i] - d[rivals].min()
                row.append(float(m <= 0.0))
                margins.append(float(np.clip(m, -MARGIN, MARGIN)))
        row += margins + [float(on[i]), float(on[others].any()), float((others & ~right).sum()) / max(n - 1, 1)]
        rows[i] = row
    return rows


@dataclass(frozen=True)
class PlateView:
    """What the pressure-plate task factor reads of a graph step, for ``B`` copies at once (numpy, float64).

    One definition for one env on its GTSAM graph (``B = 1``, :func:`plate_view` of a
    :class:`wtfg.StepResult`) and for the copies of a batched step (one pass over the batch's
    tensors per round). ``N`` robots, ``G`` goals each, ``C`` keep-clear goals each.

    Attributes:
        positions: ``(B, N, 2)`` the robots' position estimates.
        plates: ``(B, 2, 2)`` the plates' estimates (left, right).
        door, drone: ``(B,)`` the door-state estimate, ``(B, 2)`` the drone's position estimate.
        totals: ``(B, N, G, 2)`` each goal's :meth:`wtfg.PathGradients.goal_total` into its robot's velocity.
        relatives: ``(B, N, G, 2)`` the robot-frame estimates of the goals' targets.
        available: ``(B, N, G)`` bool, each goal's availability.
        clearance: ``(B, N, C, 2)`` the keep-clear goals' totals, zero where unavailable.
        explore: ``(B, 2)`` the map goal's total into the drone's velocity, zero where unavailable.
    """

    positions: np.ndarray
    plates: np.ndarray
    door: np.ndarray
    drone: np.ndarray
    totals: np.ndarray
    relatives: np.ndarray
    available: np.ndarray
    clearance: np.ndarray
    explore: np.ndarray

    def row(self, j: int, robots: int | None = None) -> PlateView:
        """Copy ``j`` with its first ``robots`` robots (an episode's own, on a shared structure)."""
        r = slice(None, robots)
        return PlateView(self.positions[j:j + 1, r], self.plates[j:j + 1], self.door[j:j + 1], self.drone[j:j + 1],
                         self.totals[j:j + 1, r], self.relatives[j:j + 1, r], self.available[j:j + 1, r],
                         self.clearance[j:j + 1, r], self.explore[j:j + 1])


def plate_view(result, names) -> PlateView:
    """The :class:`PlateView` of a :class:`wtfg.StepResult` (``B = 1``) or of a batched step's copies."""
    from wtfg.batched import BatchedStepResult
    from wtfg.paths import _goal_index

    batched = isinstance(result, BatchedStepResult)
    lift = (lambda x: x) if batched else (lambda x: x[None])
    paths = result.paths
    pairs = _goal_index(paths.paths).pairs
    grads = [lift(g.detach().numpy()) for g in paths.gradients]

    def mean(n):
        return lift(result.beliefs[n].mean.detach().numpy())

    def flags(goal):
        return np.asarray(result.goal_available[goal], dtype=bool).reshape(-1)

    B = len(flags(names.map_goal))

    def total(goal, action):  # (B, 2): goal_total's sum of the pair's paths, in their order
        sel = pairs.get((goal, action))
        if not sel:
            return np.zeros((B, 2))
        out = grads[sel[0]]
        for i in sel[1:]:
            out = out + grads[i]
        return out

    def grid(rows, *shape):  # rows[i][k] (B, ...) → (B, N, K, ...)
        if not rows or not rows[0]:
            return np.zeros((B, len(rows), 0, *shape))
        return np.stack([np.stack(r, 1) for r in rows], 1)

    N = len(names.robots)
    return PlateView(
        positions=np.stack([mean(r) for r in names.robots], 1) if N else np.zeros((B, 0, 2)),
        plates=np.stack([mean(p) for p in names.plates], 1), door=mean(names.door_state)[:, 0],
        drone=mean(names.drone),
        totals=grid([[total(g, a) for g in gs] for gs, a in zip(names.goals, names.actions)], 2),
        relatives=grid([[mean(r) for r in rs] for rs in names.relatives], 2),
        available=grid([[flags(g) for g in gs] for gs in names.goals]).astype(bool),
        clearance=grid([[total(g, a) * flags(g)[:, None] for g in gs]
                        for gs, a in zip(names.clearance_goals, names.actions)], 2),
        explore=total(names.map_goal, names.drone_action) * flags(names.map_goal)[:, None])


def view_features(view: PlateView, env: PressurePlateConfig, velocities, ids, step: int, kappa_base: float):
    """The modulator's input from copy 0 of ``view`` (a batch of one team; module docstring)."""
    pos = view.positions[0]
    team = team_features(pos, view.plates[0, 0], view.plates[0, 1], env.plate_radius)
    n = len(pos)
    robots = np.concatenate([np.asarray(ids, dtype=float).reshape(n, 1), pos,
                             np.asarray(velocities, dtype=float).reshape(n, 2) / env.ground_speed, team], 1)
    g = np.clip(view.totals[0] * kappa_base / env.ground_speed, -10, 10)
    paths = np.concatenate([g, view.relatives[0]], 2)
    context = [float(view.door[0]), *view.drone[0], step / env.max_steps]
    return ModulatorInput(torch.tensor(robots[None], dtype=torch.float32), torch.tensor([context], dtype=torch.float32),
                          torch.tensor(paths[None], dtype=torch.float32), torch.ones(1, n, dtype=torch.bool),
                          torch.from_numpy(view.available[0].copy())[None])


def features(result, names, env: PressurePlateConfig, velocities, ids, step: int, kappa_base: float):
    """The modulator's view of one step (a batch of one team)."""
    return view_features(plate_view(result, names), env, velocities, ids, step, kappa_base)


def view_commands(view: PlateView, decision: Decision, names, env: PressurePlateConfig, config: PolicyConfig,
                  choice: list | None = None) -> dict[str, np.ndarray]:
    """Velocities of every robot for the modulator's ``decision`` (and the drone's map goal), from copy 0 of
    ``view``; ``choice`` (per robot) receives the goal each follows."""
    out = {names.drone_action: clip_norm(-config.drone_gain * view.explore[0], env.drone_speed)}
    for i, action in enumerate(names.actions):
        k = int(decision.selection[0, i])
        v = np.zeros(2)
        for c in view.clearance[0, i]:
            v = v + -config.clearance_gain * c
        if choice is not None:
            choice[i] = None
        if k >= 0:
            if choice is not None:
                choice[i] = names.goals[i][k]
            if view.available[0, i, k]:
                v = v + -float(decision.gain[0, i].detach()) * view.totals[0, i, k]
        out[action] = clip_norm(v, env.ground_speed)
    return out


def _commands(helper: PressurePlatePolicy, result, decision: Decision, names, env: PressurePlateConfig):
    """Velocities of every robot for the modulator's ``decision`` (and the drone's map goal), as tensors."""
    out = view_commands(plate_view(result, names), decision, names, env, helper.config, helper.choice)
    return {k: torch.from_numpy(v) for k, v in out.items()}


class Modulated(PressurePlatePolicy):
    """A trained modulator as a pressure-plate policy (greedy choices and gains)."""

    name = "modulated"

    def __init__(self, names, env, config=None, *, policy: PathModulator):
        super().__init__(names, env, config)
        self.policy = policy.eval()
        self.reset()

    def reset(self, frame=None):
        super().reset(frame)
        n = len(self.names.robots)
        self.steps, self.velocities = 0, np.zeros((n, 2))
        self.ids = robot_ids(n, torch.Generator().manual_seed(0)).numpy()

    def command(self, result):
        inp = features(result, self.names, self.env, self.velocities, self.ids, self.steps,
                       self.policy.head.kappa_base)
        with torch.no_grad():
            d = self.policy(inp, greedy=True)
        out = _commands(self, result, d, self.names, self.env)
        self.velocities = np.array([out[a].numpy() for a in self.names.actions])
        self.steps += 1
        return out


class PressurePlateModulatorEnv(CountedWorlds, GraphModulatorEnv):
    """The pressure plate seen by the task factor (:class:`wtfg.ppo.ModulatorEnv`; batched by
    :class:`wtfg.rollouts.VectorModulatorEnv`)."""

    warmup = WARMUP  # the estimates settle while the drone explores; the robots wait

    def __init__(self, robots=(2, 3, 4), env: PressurePlateConfig | None = None, graph: GraphConfig | None = None,
                 policy: PolicyConfig | None = None):
        self.robots, self.base = tuple(robots), env or PressurePlateConfig()
        self.graph_config, self.policy_config = graph or GraphConfig(), policy or PolicyConfig()
        self._world = Worlds(lazy("wtfg.tasks.pressure_plate.graph:build_pressure_plate_graph"), self.base,
                             self.graph_config, "robots")

    def narrow(self, names, n: int):
        return dataclasses.replace(names, robots=names.robots[:n], actions=names.actions[:n],
                                   relatives=names.relatives[:n], goals=names.goals[:n],
                                   clearance_goals=names.clearance_goals[:n])

    def begin(self, seed: int):
        from wtfg.tasks.pressure_plate.driver import PressurePlateDriver

        n = self.count_for(seed)
        self.config, self.graph, self.names, self.world_key = self.episode_world(n)
        self.driver = PressurePlateDriver(PressurePlateEnv(self.config), self.names)
        self.helper = PressurePlatePolicy(self.names, self.config, self.policy_config)
        self.oracle = PressurePlateExpert(self.names, self.config.plate_radius)
        self.ids = robot_ids(n, torch.Generator().manual_seed(int(seed))).numpy()
        self.velocities, self.steps = np.zeros((n, 2)), 0
        return self.driver.reset(seed)

    _batch = None  # this step's PlateView row: set by read_batch when a vector env steps the graph

    @classmethod
    def read_batch(cls, envs, result) -> None:
        """One :func:`plate_view` per round for all ``envs`` (:meth:`wtfg.rollouts.GraphModulatorEnv.read_batch`)."""
        full = max((e.names for e in envs), key=lambda n: len(n.robots))  # the others' prefix on a shared structure
        view = plate_view(result, full)
        for j, env in enumerate(envs):
            env._batch = view.row(j, len(env.names.robots))

    def _view_of(self, result) -> PlateView:
        view, self._batch = self._batch, None
        return view if view is not None else plate_view(result, self.names)

    def warmup_actions(self, result):
        actions = {a: np.zeros(2) for a in self.names.actions}
        explore = self._view_of(result).explore[0]
        actions[self.names.drone_action] = clip_norm(-self.policy_config.drone_gain * explore, self.config.drone_speed)
        return actions

    def observe(self, result) -> ModulatorInput:
        self.view = self._view_of(result)
        return view_features(self.view, self.config, self.velocities, self.ids, self.steps,
                             self.policy_config.ground_gain)

    @property
    def kappa_base(self) -> float:
        """The robots' base gain (what AICON and the expert follow a path with)."""
        return self.policy_config.ground_gain

    def raw_observation(self) -> np.ndarray:
        """The end-to-end baselines' observation now (:func:`wtfg.tasks.pressure_plate.training.flat_observation`)."""
        from wtfg.tasks.pressure_plate.training import flat_observation

        env = self.driver.env
        return flat_observation(env, env.observations())

    def expert(self) -> torch.Tensor:
        return torch.as_tensor(self.oracle.labels(self.result), dtype=torch.long)

    def act(self, decision: Decision):
        out = view_commands(self.view, decision, self.names, self.config, self.policy_config, self.helper.choice)
        before = self.driver.episode_return
        frame = self.driver.step(out)
        self.velocities = np.array([out[a] for a in self.names.actions])
        self.steps += 1
        reward = self.driver.episode_return - before
        done = bool(self.driver.done)
        info = {}
        if done:
            from wtfg.tasks.pressure_plate.metrics import episode_metrics

            e = self.driver.env
            m = episode_metrics(e.config.robots, e.stages.stage, e.stages.entered_at, e.all_at_goal(), e.steps,
                                self.driver.episode_return)
            info = {"stage": int(e.stages.stage), "steps": int(e.steps), "stage_fraction": m.stage_fraction,
                    "success": float(m.success)}
        n = len(self.names.robots)
        terminated = done and self.driver.env.all_at_goal()  # else cut off at max_steps
        return frame, torch.full((n,), float(reward)), terminated, done and not terminated, info
