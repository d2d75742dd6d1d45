"""The handover as the end-to-end baselines see it: flat observations in, the env's own action out.

:class:`HandoverDirectEnv` is a single-agent ``gymnasium.Env`` view of :class:`~.env.HandoverEnv`
for :mod:`wtfg.end_to_end` (``wtfg train handover --method {mlp,rnn,mamba,transformer}``):

* **observation** ``(69,)`` float32 (``observation_space``: a ``Box`` with each entry's bounds from
  the env's space): every entry of the env's observation dict, flattened in the order of
  :data:`OBSERVATION_KEYS` (both end-effector positions, both arms' joint and finger positions,
  the object's pose and its two grasp points, the four obstacle boxes with their mask, the grip
  forces and grasp flags). No world factor: no estimator, no gradient path, no candidate;
* **action** ``(8,)`` (``action_space``: the env's ``Box(-1, 1, (8,), float64)``): the env's
  action, giver ``(dx, dy, dz, grip)`` then receiver, clipped to ``[-1, 1]`` (a unit displacement
  asks for 5 cm; ``grip > 0`` closes);
* **reward**: the task factor's RL reward (:func:`~.rl.step_reward`: the same potential shaping,
  obstacle penalty and success bonus, with the discount of :data:`~.rl.HANDOVER_PPO`);
* **termination**: success; **truncation**: the horizon (500 steps), as for every policy.

At an episode's end ``info`` holds its metrics: ``success``, ``giver_grasped`` (the giver held the
object at some step), ``steps``, ``return`` and ``receiver_distance`` (the receiver's end-effector
to its grasp point).

**Budget.** The paper trains its baselines for 5·10⁶ steps. The shipped models
(``tasks/handover/models/{mlp,rnn,mamba,transformer}.pt``) have the task factor's RL settings and
iteration count (:data:`~.rl.HANDOVER_PPO`, 30 iterations of 2 000 steps: 60 000 steps); their
training records sit beside them (``.json``) and results/README.md compares the budgets.
"""

from __future__ import annotations

import math
import operator

import gymnasium as gym
import numpy as np
from wtfg.tasks.handover.env import EnvConfig, HandoverEnv, ground_truth
from wtfg.tasks.handover.rl import HANDOVER_PPO, RewardConfig, step_reward

OBSERVATION_KEYS = ("ee_pos", "joint_pos", "gripper_qpos", "object_pos", "object_quat", "grasp_points",
                    "obstacles", "obstacle_mask", "grip_force", "grasping")
"""The env's observation entries, in the order they are flattened."""

OBSERVATION_SIZE = 69
"""Length of the flat observation (the sizes of :data:`OBSERVATION_KEYS` in the env's observation space)."""

ACTION_SIZE = 8
"""Length of the action: the env's."""


def flat_space(space: gym.spaces.Dict) -> gym.spaces.Box:
    """The float32 ``Box`` of :meth:`HandoverDirectEnv.flatten`'s output: each entry's bounds, in its place."""
    lows, highs = [], []
    for k in OBSERVATION_KEYS:
        sub = space[k]
        if isinstance(sub, gym.spaces.MultiBinary):
            low, high = np.zeros(sub.shape), np.ones(sub.shape)
        else:
            low, high = sub.low, sub.high
        lows.append(np.asarray(low, dtype=np.float32).reshape(-1))
        highs.append(np.asarray(high, dtype=np.float32).reshape(-1))
    return gym.spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float32)


class HandoverDirectEnv(gym.Env):
    """Single-agent handover ``gymnasium.Env`` for the end-to-end baselines (module docstring).

    Args:
        env: the environment's options (default: the training distribution, one box), or a
            :class:`~.env.HandoverEnv` to wrap (built models are reused).
        reward: the reward weights (default: the task factor's RL reward).
        gamma: the discount of the potential shaping (default: the handover PPO's).

    ``reset(seed=s)`` seeds this env's :attr:`np_random` (``super().reset``) and resets the wrapped
    env with ``seed=s``, which draws the scenario; ``options`` go to the wrapped env (e.g.
    ``{"scenario": Scenario}``). ``render()`` is the wrapped env's.
    """

    metadata = dict(HandoverEnv.metadata)

    def __init__(self, env: EnvConfig | HandoverEnv | None = None, reward: RewardConfig | None = None,
                 gamma: float = HANDOVER_PPO.gamma):
        self.env = env if isinstance(env, HandoverEnv) else HandoverEnv(env or EnvConfig())
        self.reward_config, self.gamma = reward or RewardConfig(), float(gamma)
        self.observation_size, self.action_size = OBSERVATION_SIZE, ACTION_SIZE
        self.observation_space = flat_space(self.env.observation_space)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_SIZE,), np.float64)  # the env's, not shared
        self.render_mode = self.env.render_mode
        self._truth: dict | None = None

    @staticmethod
    def flatten(obs: dict) -> np.ndarray:
        """The flat observation of one env observation dict."""
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in OBSERVATION_KEYS])

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode on scenario ``seed``; returns ``(observation, {})``."""
        super().reset(seed=None if seed is None else operator.index(seed))  # Gymnasium takes Python ints only
        obs, info = self.env.reset(seed=seed, options=options)
        self.scenario = info["scenario"]
        self._truth = ground_truth(obs, False)
        self.rest_z = float(obs["object_pos"][2])
        self.episode_return, self.giver_grasped = 0.0, bool(obs["grasping"][0])
        return self.flatten(obs), {}

    def step(self, action):
        """Apply the ``(8,)`` action; returns ``(obs, reward, terminated, truncated, info)``."""
        if self._truth is None:
            raise RuntimeError("HandoverDirectEnv.step() before reset(): call reset(seed=...) first")
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (self.action_size,) or not np.isfinite(a).all():
            raise ValueError(f"HandoverDirectEnv: the action must be {self.action_size} finite numbers "
                             f"(giver dx dy dz grip, then the receiver's), got shape {a.shape}")
        obs, _, terminated, truncated, info = self.env.step(np.clip(a, -1.0, 1.0))
        after = ground_truth(obs, info["success"])
        reward = step_reward(self._truth, after, self.scenario, self.rest_z, self.gamma, self.reward_config)
        if not math.isfinite(reward):
            raise FloatingPointError(f"handover end-to-end step {self.env.steps}: a non-finite reward")
        self._truth = after
        self.episode_return += reward
        self.giver_grasped |= bool(obs["grasping"][0])
        out = {}
        if terminated or truncated:
            out = {"success": bool(terminated), "giver_grasped": self.giver_grasped, "steps": self.env.steps,
                   "return": self.episode_return,
                   "receiver_distance": float(np.linalg.norm(obs["ee_pos"][1] - obs["grasp_points"][1]))}
        return self.flatten(obs), reward, bool(terminated), bool(truncated), out

    def render(self):
        """The wrapped env's picture (needs ``render_offscreen=True``)."""
        return self.env.render()

    def close(self) -> None:
        self.env.close()
