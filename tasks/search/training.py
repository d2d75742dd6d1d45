"""The search task for ``wtfg train search`` (registered in :data:`wtfg.learning.TRAINABLE`).

The search modulator carries the steepest-path prior (:data:`~wtfg.tasks.search.modulated.STEEPEST_PRIOR`):
its selector's logits add ``β log ‖∇^p‖``, so before any learning it follows AICON's choice
(torch seed 0: 0.754 efficiency on seeds 100–119, AICON 0.755, with the drone at 2 m/s), and
training changes the choice where that pays. Both task factors train on
:class:`~wtfg.tasks.search.modulated.SearchModulatorEnv` (2–5 targets per episode) from fresh
weights, 12 PPO iterations of 800 team steps (about 10k steps, 3.5 min on one core):

* ``rl``: PPO on the env's reward, the paper's RL: 0.758 on seeds 100–119;
* ``ld``: the same PPO with the TSP expert's bonus added to the reward
  (:class:`wtfg.supervised.ExpertBonus`, ``bonus`` per step the ground robot's choice agrees
  with the expert's), the paper's LD: 0.753. DAgger on the same expert (8 rounds, 32 episodes;
  :func:`wtfg.dagger.train_dagger`, the pressure plate's LD) reached 0.698–0.746 over nine
  runs (more rounds, fewer epochs, a step-wise replanning expert, a memory of the last choice):
  imitation misses the expert's switch when a new target is sighted, and each miss
  costs a detour;
* end-to-end baselines: :class:`SearchDirectEnv`, both robots' flat observations concatenated
  (the charted and target grids, positions, velocities, LiDAR, sensor noise) in, both
  velocities out (a 4-vector in units of each robot's speed), the env's own rewards.
"""

from __future__ import annotations

import numpy as np
from wtfg.tasks.search.env import GROUND, QUADROTOR, SearchConfig, SearchEnv
from wtfg.tasks.search.modulated import CONTEXT_FEATURES, PATH_FEATURES, ROBOT_FEATURES, SearchModulatorEnv, modulator

from wtfg.learning import TaskTraining
from wtfg.ppo import CentralCritic, PPOConfig


class SearchDirectEnv:
    """Gymnasium-style single-agent view of the search env for the end-to-end baselines."""

    def __init__(self, targets=(2, 3, 4, 5), env: SearchConfig | None = None):
        import dataclasses

        base = env or SearchConfig()
        self.targets = tuple(targets)
        self.envs = {m: SearchEnv(dataclasses.replace(base, targets=m)) for m in self.targets}

    @property
    def observation_size(self) -> int:
        e = next(iter(self.envs.values()))
        return e.observation_space(QUADROTOR).shape[0] + e.observation_space(GROUND).shape[0]

    def reset(self, seed=None):
        m = self.targets[np.random.default_rng(seed).integers(len(self.targets))]
        self.env = self.envs[m]
        obs, _ = self.env.reset(seed=seed)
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
        for i in infos.get(GROUND, {}).get("collected_now", []):
            self.collected_at[i] = self.env.steps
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
