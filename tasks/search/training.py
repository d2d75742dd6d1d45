"""The search task's training (``wtfg train search``; :attr:`wtfg.tasks.search.task.TASK`'s ``training``).

The search modulator carries the steepest-path prior (:data:`~wtfg.tasks.search.modulated.STEEPEST_PRIOR`):
its selector's logits add ``β log ‖∇^p‖``, so before any learning it follows AICON's choice, and
training changes the choice where that pays. Both task factors train on
:class:`~wtfg.tasks.search.modulated.SearchModulatorEnv` (2–5 targets per episode) from fresh
weights, 12 PPO iterations of 800 team steps (about 10k steps):

* ``rl``: PPO on the env's reward, the paper's RL;
* ``ld``: the same PPO with the TSP expert's bonus added to the reward
  (:class:`wtfg.supervised.ExpertBonus`, ``bonus`` per step the ground robot's choice agrees
  with the expert's), the paper's LD (DAgger on the same expert, :func:`wtfg.dagger.train_dagger`,
  did worse: results/README.md);
* end-to-end baselines: :class:`SearchDirectEnv`, both robots' flat observations concatenated
  (the charted and target grids, positions, velocities, LiDAR, sensor noise) in, both
  velocities out (a 4-vector in units of each robot's speed), the env's own rewards.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces
from wtfg.tasks.search.env import GROUND, QUADROTOR, SearchConfig, SearchEnv
from wtfg.tasks.search.modulated import CONTEXT_FEATURES, PATH_FEATURES, ROBOT_FEATURES, SearchModulatorEnv, modulator

from wtfg.learning import TaskTraining
from wtfg.ppo import CentralCritic, PPOConfig


class SearchDirectEnv(gymnasium.Env):
    """The search env as one ``gymnasium.Env`` for the end-to-end baselines.

    Observation: both robots' flat observations concatenated (quadrotor first), a ``float32`` box
    of :attr:`observation_size` (the same for every target count). Action: both velocities in units
    of each robot's speed, ``[-1, 1]⁴`` (quadrotor, then ground robot). Each reset draws the target
    count from ``targets`` with :attr:`np_random` (seeded by ``reset(seed=s)``: the draw of
    ``np.random.default_rng(s)``) and resets that count's :class:`SearchEnv` with ``s`` (unseeded:
    with a seed drawn from :attr:`np_random`).
    """

    metadata = {"render_modes": []}

    def __init__(self, targets=(2, 3, 4, 5), env: SearchConfig | None = None):
        import dataclasses

        base = env or SearchConfig()
        self.targets = tuple(targets)
        self.envs = {m: SearchEnv(dataclasses.replace(base, targets=m)) for m in self.targets}
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.observation_size,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

    @property
    def observation_size(self) -> int:
        e = next(iter(self.envs.values()))
        return e.observation_space(QUADROTOR).shape[0] + e.observation_space(GROUND).shape[0]

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode; returns ``(observation, {})``."""
        super().reset(seed=seed)
        m = self.targets[self.np_random.integers(len(self.targets))]
        self.env = self.envs[m]
        obs, _ = self.env.reset(seed=seed if seed is not None else int(self.np_random.integers(2**63)))
        self.last = np.concatenate([obs[QUADROTOR], obs[GROUND]])
        self.collected_at, self.episode_return = np.full(m, -1), 0.0
        return self.last, {}

    def step(self, action):
        """Both velocities in units of the speeds; at the episode's end ``info`` holds its search metrics."""
        from wtfg.tasks.search.metrics import episode_metrics

        c = self.env.config
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        obs, rewards, terms, truncs, infos = self.env.step({QUADROTOR: a[:2] * c.drone_speed,
                                                            GROUND: a[2:] * c.ground_speed})
        if obs:
            self.last = np.concatenate([obs[QUADROTOR], obs[GROUND]])
        self.collected_at[infos[GROUND]["collected_now"]] = self.env.steps
        reward = float(rewards[GROUND])
        self.episode_return += reward
        term, trunc = bool(terms[GROUND]), bool(truncs[GROUND])
        info = {}
        if term or trunc:
            m = episode_metrics(self.collected_at, self.env.steps, c.max_steps, self.episode_return)
            info = {"efficiency": m.efficiency, "found": m.found, "targets": m.targets, "steps": m.steps,
                    "return": m.episode_return}
        return self.last, reward, term, trunc, info


TRAINING = TaskTraining(
    name="search",
    modulator_env=SearchModulatorEnv,
    modulator=modulator,
    critic=lambda: CentralCritic(ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES),
    direct_env=SearchDirectEnv,
    direct_dims=(SearchDirectEnv(targets=(2,)).observation_size, 4),
    ppo=PPOConfig(frames_per_batch=800, minibatch=200),
    iterations={"default": 10, "rl": 12, "ld": 12},
)
