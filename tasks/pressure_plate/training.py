"""The pressure plate for ``wtfg train pressure-plate`` (its :attr:`wtfg.task.Task.training`).

* ``rl``: PPO with per-robot GAE against the central critic on
  :class:`~wtfg.tasks.pressure_plate.modulated.PressurePlateModulatorEnv` (N ∈ {2, 3, 4} robots
  per episode, the team reward with the hold budget of :mod:`wtfg.tasks.pressure_plate.stage`).
  The shipped ``models/rl.pt`` is PPO *started from the LD modulator* (``wtfg train
  pressure-plate --method rl --init tasks/pressure_plate/models/ld.pt --iterations 16``): RL
  fine-tuning from demonstrations, not the paper's RL from scratch, which learned nothing here
  within the budgets tried (results/README.md, "Training notes").
* ``ld``: :func:`train_ld`, DAgger on the E.3 oracle: the modulator's selector is fitted by
  cross-entropy to the oracle's labels of the states *its own* rollouts visit (the first round
  follows the oracle, later rounds mix in the learner with a decaying share ``β``, the labelled
  states accumulate). This departs from the paper's LD, PPO with a per-step expert bonus
  (:class:`wtfg.supervised.ExpertBonus`), which was too weak against the paper's unbounded
  plate-holding reward (results/README.md, "Training notes"). The oracle answers at every
  state, so supervised learning on the learner's states needs no exploration and no reward. The
  shipped ``models/ld.pt`` is seed 0 with the defaults (8 rounds of 32 episodes).
* end-to-end baselines: :class:`PressurePlateDirectEnv`, every robot's flat observation (zero
  slots up to ``max_robots`` so one network serves every team size) and the quadrotor's in, every
  velocity out, the env's own team reward.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from wtfg.tasks.pressure_plate.env import QUADROTOR, PressurePlateConfig, PressurePlateEnv
from wtfg.tasks.pressure_plate.modulated import (
    CONTEXT_FEATURES,
    PATH_FEATURES,
    ROBOT_FEATURES,
    PressurePlateModulatorEnv,
    modulator,
)

from wtfg.dagger import DaggerConfig, train_dagger
from wtfg.learning import TaskTraining
from wtfg.ppo import CentralCritic, PPOConfig

MAX_ROBOTS = 6
"""Robot slots of :class:`PressurePlateDirectEnv` (the largest team of the evaluation's sweep)."""


LD = DaggerConfig(rounds=8, episodes=4, beta=0.5, epochs=20, batch=256, lr=1e-3)
"""The LD budget of the shipped model: 8 DAgger rounds of 4 episodes (about 7.3k team steps)."""


def train_ld(out, seed: int = 0, progress: bool = False, config: DaggerConfig | None = None,
             env: PressurePlateConfig | None = None, robots: tuple = (2, 3, 4)) -> dict:
    """DAgger on the E.3 oracle (:func:`wtfg.dagger.train_dagger`) into ``out``; returns the training record.

    ``robots``: the team sizes drawn per episode. ``curve.csv`` has one row per round (team steps,
    the oracle's share ``beta``, the learner's greedy agreement with the oracle on its own states,
    the round's mean return, stage, stage fraction and successes, the fit's loss and accuracy).
    """
    torch.manual_seed(seed)
    policy = modulator()
    record = train_dagger(policy, PressurePlateModulatorEnv(robots=robots, env=env), out, config=config or LD,
                          seed=seed, task="pressure-plate", progress=progress)
    return {**record, "robots": list(robots)}


def _ld(out, seed: int, progress: bool) -> dict:
    return train_ld(out, seed, progress)


def flat_observation(env, obs: dict, max_robots: int = MAX_ROBOTS) -> np.ndarray:
    """The end-to-end baselines' observation of ``env`` (a :class:`PressurePlateEnv`) from its agents' ``obs``:
    ``max_robots`` robot slots (a robot's own observation and a 1; zeros for an empty slot), then the
    quadrotor's with its robot positions padded to ``max_robots`` (:class:`PressurePlateDirectEnv`)."""
    c, M = env.config, max_robots
    robot_size = 8 + 2 * c.lidar_rays + 1
    out = np.zeros(M * robot_size + 4 + 2 * M + 5 + c.grid * c.grid, dtype=np.float32)
    for i, a in enumerate(env.robot_agents):
        k = i * robot_size
        out[k:k + robot_size - 1] = obs[a]
        out[k + robot_size - 1] = 1.0
    q, n = obs[QUADROTOR], len(env.robot_agents)
    k = M * robot_size
    out[k:k + 4] = q[:4]
    out[k + 4:k + 4 + 2 * n] = q[4:4 + 2 * n]
    out[k + 4 + 2 * M:] = q[4 + 2 * n:]
    return out


class PressurePlateDirectEnv(gymnasium.Env):
    """The pressure plate as one ``gymnasium.Env`` for the end-to-end baselines.

    Observation: ``max_robots`` robot slots, each a robot's own flat observation (position,
    velocity, door, goal, LiDAR distances and hit IDs) and a 1 for a present robot (zeros for an
    empty slot), then the quadrotor's observation with its robot positions padded to
    ``max_robots``: a ``float32`` box of :attr:`observation_size` (the same for every team size).
    Action: the quadrotor's then each slot's velocity, in units of the speeds, ``[-1, 1]`` of
    :attr:`action_size` ``= 2 + 2 max_robots`` (empty slots are ignored). Reward: the env's team
    reward. At the end ``info`` holds the episode's metrics (``stage_fraction``, ``success``,
    ``stage``, ``steps``, ``return``), else it is empty.

    Each reset draws the team size from ``robots`` with :attr:`np_random` (seeded by
    ``reset(seed=s)``: the draw of ``np.random.default_rng(s)``) and resets that size's
    :class:`PressurePlateEnv` with ``s`` (unseeded: with a seed drawn from :attr:`np_random`).
    """

    metadata = {"render_modes": []}

    def __init__(self, robots=(2, 3, 4), env: PressurePlateConfig | None = None, max_robots: int = MAX_ROBOTS):
        import dataclasses

        base = env or PressurePlateConfig()
        self.robots, self.max_robots = tuple(robots), int(max_robots)
        if not self.robots or max(self.robots) > self.max_robots or min(self.robots) < 1:
            raise ValueError(f"PressurePlateDirectEnv: team sizes {self.robots} must lie in 1..{self.max_robots} "
                             f"(raise max_robots for larger teams; the trained baselines use {MAX_ROBOTS})")
        self.envs = {n: PressurePlateEnv(dataclasses.replace(base, robots=n)) for n in self.robots}
        c = base
        self.robot_size = 8 + 2 * c.lidar_rays + 1
        self.quad_size = 4 + 2 * self.max_robots + 5 + c.grid * c.grid
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.observation_size,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (self.action_size,), np.float32)

    @property
    def observation_size(self) -> int:
        """Length of the flat observation."""
        return self.max_robots * self.robot_size + self.quad_size

    @property
    def action_size(self) -> int:
        """Length of the action: the quadrotor's and every slot's velocity."""
        return 2 + 2 * self.max_robots

    def _flat(self, obs: dict) -> np.ndarray:
        return flat_observation(self.env, obs, self.max_robots)

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode (team size drawn from ``robots`` by ``seed``); returns ``(observation, {})``."""
        super().reset(seed=seed)
        n = self.robots[self.np_random.integers(len(self.robots))]
        self.env = self.envs[n]
        obs, _ = self.env.reset(seed=seed if seed is not None else int(self.np_random.integers(2**63)))
        self.last, self.episode_return = self._flat(obs), 0.0
        return self.last, {}

    def step(self, action):
        """Every velocity in units of the speeds; returns ``(obs, reward, terminated, truncated, info)``."""
        from wtfg.tasks.pressure_plate.metrics import episode_metrics

        e, c = self.env, self.env.config
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (self.action_size,) or not np.isfinite(a).all():
            raise ValueError(f"PressurePlateDirectEnv: the action must be {self.action_size} finite numbers "
                             f"(quadrotor, then {self.max_robots} robot slots), got shape {a.shape}")
        a = np.clip(a, -1.0, 1.0)
        actions = {QUADROTOR: a[:2] * c.drone_speed}
        for i, agent in enumerate(e.robot_agents):
            actions[agent] = a[2 + 2 * i:4 + 2 * i] * c.ground_speed
        obs, rewards, terms, truncs, _ = e.step(actions)
        if obs:
            self.last = self._flat(obs)
        reward = float(rewards[QUADROTOR])
        self.episode_return += reward
        term, trunc = bool(terms[QUADROTOR]), bool(truncs[QUADROTOR])
        info = {}
        if term or trunc:
            success = e.all_at_goal()
            m = episode_metrics(c.robots, e.stages.stage, e.stages.entered_at, success, e.steps, self.episode_return)
            info = {"stage_fraction": m.stage_fraction, "success": m.success, "stage": m.stage, "steps": m.steps,
                    "return": m.episode_return}
        return self.last, reward, term, trunc, info


_DIMS = PressurePlateDirectEnv(robots=(2,))

TRAINING = TaskTraining(
    name="pressure-plate",
    modulator_env=PressurePlateModulatorEnv,
    modulator=modulator,
    critic=lambda: CentralCritic(ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES),
    direct_env=PressurePlateDirectEnv,
    direct_dims=(_DIMS.observation_size, _DIMS.action_size),
    ppo=PPOConfig(frames_per_batch=800, minibatch=200),
    iterations={"default": 8},
    ld=_ld,
)
