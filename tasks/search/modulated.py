"""The learned task factor on the search task: what the modulator sees, the training env, the policy.

The ground robot is the modulated robot: per step the modulator chooses which target goal it
follows and with what gain, ``v = clip(−κ ∇_a g_choice)`` (plus the obstacles' keep-clear
commands); the quadrotor explores along the map goal's steepest path
(:meth:`~wtfg.tasks.search.policies.SearchPolicy.explore`). Its inputs (appendix B.1, in the
count-invariant form of :class:`wtfg.modulator.PathModulator`):

* robot: identifier, the ground robot's own position estimate, its last velocity;
* context: the drone's position estimate, the mean cell entropy of the map, the sensor-noise
  scalar the quadrotor observes, the fraction of the step budget used;
* one entry per target goal: the first two components of the gradient of its steepest path
  into the ground robot's velocity (:func:`step_view`; scaled by ``κ_base``, so 1 means
  "saturates the speed", clipped to ±:data:`GRADIENT_CLIP`), and the robot-frame estimate of the target; available
  while the goal is (seen by the drone, not collected).

The selector adds ``β log ‖∇^p‖`` to each target's logit (:data:`STEEPEST_PRIOR`, ``β`` learned):
a structural prior beyond appendix B.1 that makes the untrained modulator AICON's steepest
choice. ``modulator(steepest_prior=None)`` is the paper's selector without it.

:class:`SearchModulatorEnv` is the task as :class:`wtfg.ppo.ModulatorEnv` (rewards from the
env, the TSP expert as ``expert()``, a 5-step AICON warm-up, the number of targets drawn from
``targets`` per episode); :class:`Modulated` runs a trained modulator as a search policy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from wtfg.tasks.planar.control import clip_norm
from wtfg.tasks.planar.episodes import CountedWorlds, Worlds
from wtfg.tasks.search.env import SearchConfig, SearchEnv
from wtfg.tasks.search.graph import GraphConfig, build_search_graph
from wtfg.tasks.search.policies import PolicyConfig, SearchPolicy, TspExpert

from wtfg.modulator import Decision, ModulatorInput, PathModulator
from wtfg.rollouts import GraphModulatorEnv

ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES = 5, 5, 4
WARMUP = 5
GRADIENT_CLIP = 100.0
"""Bound on the scaled gradient features (``∇ · κ_base / speed``). It must lie above the target
goals' scaled gradients, so that the steepest-path prior can still rank them: a tighter bound
flattens the largest to one norm and the untrained selector stops making AICON's choice
(measured in results/README.md)."""
STEEPEST_PRIOR = 5.0
"""``β0`` of the selector's steepest-path prior (:class:`wtfg.modulator.SelectorGainHead`): a
gradient twice another's gets ``5 log 2 ≈ 3.5`` more logit, enough for the untrained selector to
make AICON's choice between target goals of clearly different norms (:data:`GRADIENT_CLIP`)."""


def modulator(kappa_base: float = PolicyConfig().ground_gain, steepest_prior: float | None = STEEPEST_PRIOR
              ) -> PathModulator:
    """A fresh search modulator (its input sizes are this module's)."""
    return PathModulator(ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES, kappa_base=kappa_base,
                         steepest_prior=steepest_prior)


@dataclass(frozen=True)
class StepView:
    """What the search task factor reads of a graph step, for ``B`` copies at once (numpy, float64).

    One definition for one env on its GTSAM graph (``B = 1``, :func:`step_view` of a
    :class:`wtfg.StepResult`) and for the copies of a batched step (a
    :class:`wtfg.batched.BatchedStepResult`: one pass over the batch's tensors per round, not one
    per copy). Every gradient is unscaled; the gains apply where it is followed.

    Attributes:
        ground, drone: ``(B, 2)`` the two robots' position estimates.
        entropy: ``(B,)`` the map goal's cost per cell (its mean cell entropy).
        steepest: ``(B, G, 2)`` per target goal, the gradient of its steepest available path into the
            ground robot's velocity (zero where none is available).
        totals: ``(B, G, 2)`` per target goal, the sum of its paths' gradients into that velocity.
        relatives: ``(B, G, 2)`` the ground-frame estimates of the targets.
        available: ``(B, G)`` bool, each target goal's availability.
        explore: ``(B, 2)`` the map goal's steepest available path into the quadrotor's velocity.
        clearance: ``(B, C, 2)`` per obstacle's keep-clear goal, the sum of its paths into the ground
            robot's velocity, zero where the goal is unavailable.
    """

    ground: np.ndarray
    drone: np.ndarray
    entropy: np.ndarray
    steepest: np.ndarray
    totals: np.ndarray
    relatives: np.ndarray
    available: np.ndarray
    explore: np.ndarray
    clearance: np.ndarray

    def row(self, j: int, goals: int | None = None) -> StepView:
        """Copy ``j`` as a view of one copy (its first ``goals`` target goals: an episode's own, on a shared
        structure)."""
        g = slice(None, goals)
        return StepView(self.ground[j:j + 1], self.drone[j:j + 1], self.entropy[j:j + 1],
                        self.steepest[j:j + 1, g], self.totals[j:j + 1, g], self.relatives[j:j + 1, g],
                        self.available[j:j + 1, g], self.explore[j:j + 1], self.clearance[j:j + 1])

    def follow(self, k: int, gain: float) -> np.ndarray:
        """``(2,)`` copy 0's ``-κ ∇_a g_k`` of target goal ``k`` (:meth:`SearchPolicy.follow`; 0 if unavailable)."""
        return -gain * self.totals[0, k] if self.available[0, k] else np.zeros(2)

    def keep_clear(self, gain: float) -> np.ndarray:
        """``(2,)`` copy 0's sum of the obstacles' keep-clear commands (:meth:`SearchPolicy.clearance`)."""
        v = np.zeros(2)
        for c in self.clearance[0]:
            v = v + -gain * c
        return v


def _steepest_of(gradients: np.ndarray, available: np.ndarray, of_goal: np.ndarray) -> np.ndarray:
    """``(B, d)`` per copy the gradient of largest norm among the available paths of ``of_goal`` ``(P,)``
    (the first of equal norms, as :func:`wtfg.rules.steepest`; zero where none)."""
    norms = np.where(available & of_goal, np.linalg.norm(gradients, axis=2), -1.0)
    best = norms.argmax(1)
    picked = gradients[np.arange(len(gradients)), best]
    return np.where(norms.max(1)[:, None] >= 0, picked, 0.0)


def step_view(result, names) -> StepView:
    """The :class:`StepView` of a :class:`wtfg.StepResult` (``B = 1``) or of a batched step's copies."""
    from wtfg.batched import BatchedStepResult

    batched = isinstance(result, BatchedStepResult)
    lift = (lambda x: x) if batched else (lambda x: x[None])

    def mean(n):
        return lift(result.beliefs[n].mean.detach().numpy())

    def flags(goal):
        return np.asarray(result.goal_available[goal], dtype=bool).reshape(-1)

    def action_paths(action):
        ap = result.paths.for_action(action)
        return (lift(ap.gradients.detach().numpy()), lift(np.asarray(ap.available, dtype=bool)),
                np.array([p.goal for p in ap.paths]))

    grads, avail, of = action_paths(names.ground_action)
    steep = [_steepest_of(grads, avail, of == g) for g in names.goals]
    totals = [(grads * (of == g)[None, :, None]).sum(1) for g in names.goals]
    clear = [(grads * (of == g)[None, :, None]).sum(1) * flags(g)[:, None] for g in names.clearance_goals]
    dgrads, davail, dof = action_paths(names.drone_action)
    B = len(grads)

    def stack(rows, *shape):  # per goal (B, ...) → (B, goals, ...)
        return np.stack(rows, 1) if rows else np.zeros((B, 0, *shape))

    return StepView(
        ground=mean(names.ground), drone=mean(names.drone),
        entropy=np.asarray(result.goal_costs[names.map_goal], dtype=float).reshape(-1) / max(len(names.occupancy), 1),
        steepest=stack(steep, 2), totals=stack(totals, 2), relatives=stack([mean(r) for r in names.relatives], 2),
        available=stack([flags(g) for g in names.goals]).astype(bool),
        explore=_steepest_of(dgrads, davail, dof == names.map_goal), clearance=stack(clear, 2))


def batch_features(view: StepView, envs, velocities: np.ndarray, steps: np.ndarray, kappa_base: float
                   ) -> ModulatorInput:
    """The modulator's inputs of ``B`` teams (one robot each) from the copies of ``view`` (module docstring).

    ``envs``: each copy's :class:`SearchConfig`; ``velocities`` ``(B, 2)`` the ground robots' last commands,
    ``steps`` ``(B,)`` the decisions so far."""
    speed = np.array([e.ground_speed for e in envs], dtype=float)[:, None]
    B = len(speed)
    robot = np.concatenate([np.full((B, 1), 0.5), view.ground, np.asarray(velocities) / speed], 1)
    context = np.stack([view.drone[:, 0], view.drone[:, 1], view.entropy,
                        np.array([e.sensor_noise * 10 for e in envs]),
                        np.asarray(steps) / np.array([e.max_steps for e in envs])], 1)
    # each goal's steepest path, the per-path view AICON ranks by (ranking by the sum of the goal's paths
    # chooses differently: max-grad 0.686 against AICON's 0.702 on seeds 100–119)
    g = np.clip(view.steepest * kappa_base / speed[:, :, None], -GRADIENT_CLIP, GRADIENT_CLIP)
    paths = np.concatenate([g, view.relatives], 2)
    return ModulatorInput(torch.tensor(robot[:, None], dtype=torch.float32),
                          torch.tensor(context, dtype=torch.float32),
                          torch.tensor(paths[:, None], dtype=torch.float32), torch.ones(B, 1, dtype=torch.bool),
                          torch.from_numpy(view.available.copy())[:, None])


def features(result, names, env: SearchConfig, velocity, step: int, kappa_base: float) -> ModulatorInput:
    """The modulator's view of one step of the search graph (a batch of one team of one robot)."""
    return batch_features(step_view(result, names), [env], np.asarray(velocity)[None], np.array([step]), kappa_base)


class Modulated(SearchPolicy):
    """A trained modulator as a search policy: the ground robot follows its greedy choice and gain."""

    name = "modulated"

    def __init__(self, names, env, config=None, driver=None, *, policy: PathModulator):
        super().__init__(names, env, config, driver)
        self.policy, self.steps, self.velocity = policy.eval(), 0, np.zeros(2)

    def reset(self, frame):
        super().reset(frame)
        self.steps, self.velocity = 0, np.zeros(2)

    def command(self, result):
        n = self.names
        drone = self.explore(result)
        inp = features(result, n, self.env, self.velocity, self.steps, self.policy.head.kappa_base)
        with torch.no_grad():
            d = self.policy(inp, greedy=True)
        k = int(d.selection[0, 0])
        self.choice = None if k < 0 else n.goals[k]
        ground = self.clearance(result)
        if self.choice is not None:
            ground = ground + self.follow(result, self.choice, n.ground_action, float(d.gain[0, 0]))
        ground = clip_norm(ground, self.env.ground_speed)
        self.velocity, self.steps = ground.numpy(), self.steps + 1
        return {n.drone_action: clip_norm(drone, self.env.drone_speed), n.ground_action: ground}


class SearchModulatorEnv(CountedWorlds, GraphModulatorEnv):
    """The search task seen by the task factor (:class:`wtfg.ppo.ModulatorEnv`; batched by
    :class:`wtfg.rollouts.VectorModulatorEnv`).

    Args:
        targets: the target counts an episode draws from (count variation within batches).
        env: the rest of the world's options.
    """

    warmup = WARMUP  # the estimates settle while the drone explores; the ground robot waits

    def __init__(self, targets=(2, 3, 4, 5), env: SearchConfig | None = None, graph: GraphConfig | None = None,
                 policy: PolicyConfig | None = None):
        self.targets, self.base = tuple(targets), env or SearchConfig()
        self.graph_config, self.policy_config = graph or GraphConfig(), policy or PolicyConfig()
        self._world = Worlds(build_search_graph, self.base, self.graph_config, "targets")

    def narrow(self, names, n: int):
        return dataclasses.replace(names, targets=names.targets[:n], relatives=names.relatives[:n],
                                   goals=names.goals[:n])

    def begin(self, seed: int):
        from wtfg.tasks.search.driver import SearchDriver

        self.config, self.graph, self.names, self.world_key = self.episode_world(self.count_for(seed))
        driver = SearchDriver(SearchEnv(self.config), self.names)
        # a shared graph reads the collection flags of its every target
        self.driver = PaddedCollection(driver, self.shared) if self.shared else driver
        self.helper = SearchPolicy(self.names, self.config, self.policy_config)
        self.expert_oracle = TspExpert(self.names)
        self.velocity, self.steps = np.zeros(2), 0
        return self.driver.reset(seed)

    _batch = None  # (this step's StepView row, the batch's inputs, row): set by read_batch in a vector env

    @classmethod
    def read_batch(cls, envs, result) -> None:
        """Read the batched step ``result`` of ``envs`` (copy ``j`` is ``envs[j]``'s) for all of them at once:
        one :func:`step_view` and one :func:`batch_features` per round instead of one per copy
        (:meth:`wtfg.rollouts.GraphModulatorEnv.read_batch`)."""
        full = max((e.names for e in envs), key=lambda n: len(n.goals))  # on a shared structure the others' prefix
        view = step_view(result, full)
        inputs = batch_features(view, [e.config for e in envs], np.stack([e.velocity for e in envs]),
                                np.array([e.steps for e in envs]), envs[0].policy_config.ground_gain)
        for j, env in enumerate(envs):
            env._batch = (view.row(j, len(env.names.goals)), inputs, j)

    def _view_of(self, result) -> StepView:
        return self._batch[0] if self._batch is not None else step_view(result, self.names)

    def warmup_actions(self, result):
        drone = self.policy_config.drone_gain * -self._view_of(result).explore[0]
        self._batch = None
        return {self.names.drone_action: clip_norm(drone, self.config.drone_speed),
                self.names.ground_action: np.zeros(2)}

    def observe(self, result) -> ModulatorInput:
        self.view = self._view_of(result)
        if self._batch is not None:
            _, inputs, j = self._batch
            self._batch = None
            return inputs.team(j, len(self.names.goals))
        return batch_features(self.view, [self.config], self.velocity[None], np.array([self.steps]),
                              self.policy_config.ground_gain)

    @property
    def kappa_base(self) -> float:
        """The ground robot's base gain (what AICON and the expert follow a path with)."""
        return self.policy_config.ground_gain

    def raw_observation(self) -> np.ndarray:
        """The end-to-end baselines' observation now: both robots' flat observations, quadrotor first
        (:class:`wtfg.tasks.search.training.SearchDirectEnv`'s)."""
        from wtfg.tasks.search.env import GROUND, QUADROTOR

        obs = self.driver.env.observations()
        return np.concatenate([obs[QUADROTOR], obs[GROUND]])

    def expert(self) -> torch.Tensor:
        goal = self.expert_oracle.label(self.result)[self.names.ground_action]
        return torch.tensor([-1 if goal is None else self.names.goals.index(goal)])

    def act(self, decision: Decision):
        n, view, c = self.names, self.view, self.policy_config
        drone = c.drone_gain * -view.explore[0]
        k = int(decision.selection[0, 0])
        ground = view.keep_clear(c.clearance_gain)
        if k >= 0 and view.available[0, k]:
            ground = ground + view.follow(k, float(decision.gain[0, 0].detach()))
        ground = clip_norm(ground, self.config.ground_speed)
        before = self.driver.episode_return
        frame = self.driver.step({n.drone_action: clip_norm(drone, self.config.drone_speed), n.ground_action: ground})
        self.velocity, self.steps = ground, self.steps + 1
        reward = self.driver.episode_return - before
        done = bool(self.driver.done)
        info = {}
        if done:
            from wtfg.tasks.search.metrics import episode_metrics

            m = episode_metrics(self.driver.collected_at, self.driver.env.steps, self.config.max_steps,
                                self.driver.episode_return)
            info = {"efficiency": m.efficiency, "found": m.found, "targets": m.targets}
        terminated = done and bool(self.driver.env.collected.all())  # else cut off at max_steps
        reward = torch.tensor([reward], dtype=torch.float32)
        return frame, reward, terminated, done and not terminated, info


class PaddedCollection:
    """A search driver whose frames carry the ``collected`` flags padded with zeros to ``size`` targets (the
    shared graph's, :meth:`SearchModulatorEnv.share_structure`); everything else is the driver's."""

    def __init__(self, driver, size: int):
        self.driver, self.size = driver, int(size)

    def reset(self, seed=None):
        return self._pad(self.driver.reset(seed))

    def step(self, actions):
        return self._pad(self.driver.step(actions))

    def __getattr__(self, name):
        return getattr(self.driver, name)

    def _pad(self, frame):
        z = dict(frame.measurements)
        c = np.asarray(z["collected"], dtype=float)
        z["collected"] = np.concatenate([c, np.zeros(self.size - len(c))])
        return dataclasses.replace(frame, measurements=z)
