"""The search task for ``wtfg train search`` (registered in :data:`wtfg.learning.TRAINABLE`).

The search modulator carries the steepest-path prior (:data:`~wtfg.tasks.search.modulated.STEEPEST_PRIOR`):
its selector's logits add ``β log ‖∇^p‖``, so before any learning it follows AICON's choice
(0.693 efficiency on seeds 100–119, AICON 0.702), and training changes the choice where that pays.

* ``rl``: PPO on :class:`~wtfg.tasks.search.modulated.SearchModulatorEnv` (2–5 targets per
  episode) from fresh weights, the paper's RL. The shipped ``models/rl.pt`` is ``wtfg train
  search --method rl --seed 0 --iterations 12`` (10 274 team steps, 9 min under load): 0.697 on
  seeds 100–119. Without the prior, 30 iterations (26k steps) reached only 0.648; started from
  the LD model (``--init tasks/search/models/ld.pt``) the same 12 iterations give 0.686;
* ``ld``: DAgger (:func:`wtfg.dagger.train_dagger`) on the same env with the TSP expert as the
  oracle: the modulator imitates the expert's target on its own states (8 rounds, 3 130 steps,
  76 s): 0.681 on seeds 100–119 (0.666 without the prior). The paper's LD adds the oracle as a
  bonus to PPO's reward instead (:class:`wtfg.supervised.ExpertBonus`); with this budget the
  bonus-trained modulator stayed below AICON (0.661 against 0.690 efficiency);
* end-to-end baselines: :class:`SearchDirectEnv`, both robots' flat observations concatenated
  (the charted and target grids, positions, velocities, LiDAR, sensor noise) in, both
  velocities out (a 4-vector in units of each robot's speed), the env's own rewards.
"""

from __future__ import annotations

import numpy as np
from wtfg.tasks.search.env import GROUND, QUADROTOR, SearchConfig, SearchEnv
from wtfg.tasks.search.modulated import CONTEXT_FEATURES, PATH_FEATURES, ROBOT_FEATURES, SearchModulatorEnv, modulator

from wtfg.dagger import DaggerConfig, train_dagger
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


LD = DaggerConfig(rounds=8, episodes=4)
"""The LD budget: 8 DAgger rounds of 4 episodes (about 5k team steps)."""


def _ld(out, seed: int, progress: bool) -> dict:
    return train_dagger(modulator(), SearchModulatorEnv(), out, config=LD, seed=seed, task="search",
                        progress=progress)


TRAINING = TaskTraining(
    name="search",
    modulator_env=SearchModulatorEnv,
    modulator=modulator,
    critic=lambda: CentralCritic(ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES),
    direct_env=SearchDirectEnv,
    direct_dims=(SearchDirectEnv(targets=(2,)).observation_size, 4),
    ppo=PPOConfig(frames_per_batch=800, minibatch=200),
    iterations={"default": 10},
    ld=_ld,
)
