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
  into the ground robot's velocity (:func:`wtfg.rules.steepest_step`; scaled by ``κ_base``, so 1 means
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

import numpy as np
import torch
from wtfg.tasks.planar.control import clip_norm
from wtfg.tasks.planar.episodes import CountedWorlds, Worlds
from wtfg.tasks.search.env import SearchConfig, SearchEnv
from wtfg.tasks.search.graph import GraphConfig, build_search_graph
from wtfg.tasks.search.policies import PolicyConfig, SearchPolicy, TspExpert

from wtfg.modulator import Decision, ModulatorInput, PathModulator
from wtfg.rollouts import GraphModulatorEnv
from wtfg.rules import steepest_step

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


def features(result, names, env: SearchConfig, velocity, step: int, kappa_base: float) -> ModulatorInput:
    """The modulator's view of one step of the search graph (a batch of one team of one robot)."""
    b = result.beliefs
    ground = b[names.ground].mean.numpy()
    robot = torch.tensor([[[0.5, *ground, *np.asarray(velocity) / env.ground_speed]]], dtype=torch.float32)
    entropy = float(result.goal_costs[names.map_goal]) / max(len(names.occupancy), 1)
    context = torch.tensor([[*b[names.drone].mean.numpy(), entropy, env.sensor_noise * 10, step / env.max_steps]],
                           dtype=torch.float32)
    rows, mask, ground_paths = [], [], result.paths.for_action(names.ground_action)
    for goal, rel in zip(names.goals, names.relatives):
        # the goal's steepest path, the per-path view AICON ranks by (ranking by the sum of the
        # goal's paths chooses differently: max-grad 0.686 against AICON's 0.702 on seeds 100–119)
        g = steepest_step(ground_paths, goal=goal).numpy() * kappa_base / env.ground_speed
        rows.append([*np.clip(g[:2], -GRADIENT_CLIP, GRADIENT_CLIP), *b[rel].mean.numpy()])
        mask.append(bool(result.goal_available[goal]))
    paths = torch.tensor([[rows]], dtype=torch.float32)
    return ModulatorInput(robot, context, paths, torch.ones(1, 1, dtype=torch.bool), torch.tensor([[mask]]))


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

    def warmup_actions(self, result):
        drone = self.helper.explore(result)
        return {self.names.drone_action: clip_norm(drone, self.config.drone_speed).numpy(),
                self.names.ground_action: np.zeros(2)}

    def observe(self, result) -> ModulatorInput:
        return features(result, self.names, self.config, self.velocity, self.steps, self.policy_config.ground_gain)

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
        n, r = self.names, self.result
        drone = self.helper.explore(r)
        k = int(decision.selection[0, 0])
        ground = self.helper.clearance(r)
        if k >= 0 and bool(r.goal_available[n.goals[k]]):
            ground = ground + self.helper.follow(r, n.goals[k], n.ground_action, float(decision.gain[0, 0].detach()))
        ground = clip_norm(ground, self.config.ground_speed)
        before = self.driver.episode_return
        frame = self.driver.step({n.drone_action: clip_norm(drone, self.config.drone_speed).numpy(),
                                  n.ground_action: ground.numpy()})
        self.velocity, self.steps = ground.numpy(), self.steps + 1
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
