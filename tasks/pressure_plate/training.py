"""The pressure plate for ``wtfg train pressure-plate`` (registered in :data:`wtfg.learning.TRAINABLE`).

* ``rl``: PPO with per-robot GAE against the central critic on
  :class:`~wtfg.tasks.pressure_plate.modulated.PressurePlateModulatorEnv` (N ∈ {2, 3, 4} robots
  per episode, the team reward). The shipped ``models/rl.pt`` (seed 0, 8 iterations, 7080 team
  steps, 17 min) solves none of 30 episodes at N = 3 (stage fraction 0); 12 of them end with a
  return above 100, robots parked on the left plate (the trap described under ``ld``).
* ``ld``: :func:`train_ld`, DAgger on the E.3 oracle: the modulator's selector is fitted by
  cross-entropy to the oracle's labels of the states *its own* rollouts visit (the first round
  follows the oracle, later rounds mix in the learner with a decaying share ``β``, the labelled
  states accumulate). This departs from the paper's LD, PPO with a per-step expert bonus
  (:class:`wtfg.supervised.ExpertBonus`, 0.3 per agreeing robot), which is too weak against this
  task's team reward: the reward pays ``+0.5`` per robot on the left plate for every stage-0
  step, so three robots parked on the left plate for the whole episode earn 320–380 per robot
  (seeds 5, 6 at N = 3), the oracle's solution 66–73 (goal and completion rewards included), and
  even with the bonus (6–14 for the parked team, 31–41 for the oracle) the parked team's return
  is three times the solver's. The bonus would have to exceed 2.9 (seed 5) and 3.6 (seed 6) per agreeing robot-step
  before following the oracle paid more. PPO on the reward alone (``rl``) faces the same trap.
  The oracle answers at every state, so supervised learning on the learner's states needs no
  exploration and no reward. The shipped ``models/ld.pt`` (seed 0, the defaults: 8 rounds, 32
  episodes, 7293 team steps, 24 min on a loaded 2-core machine) reaches a mean stage fraction of
  0.867 at N = 3 (24 of 30 episodes solved; ``wtfg eval pressure-plate --methods ld --seeds 3
  --episodes 10 --no-sweeps``); its greedy choice agreed with the oracle on 76 % of the
  robot-steps of its last round's own rollouts (20 % before training).
* end-to-end baselines: :class:`PressurePlateDirectEnv`, every robot's flat observation (zero
  slots up to ``max_robots`` so one network serves every team size) and the quadrotor's in, every
  velocity out, the env's own team reward.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from wtfg.tasks.pressure_plate.env import QUADROTOR, PressurePlateConfig, PressurePlateEnv
from wtfg.tasks.pressure_plate.modulated import (
    CONTEXT_FEATURES,
    PATH_FEATURES,
    ROBOT_FEATURES,
    PressurePlateModulatorEnv,
    modulator,
)

from wtfg.config import option
from wtfg.learning import TaskTraining
from wtfg.modulator import Decision
from wtfg.ppo import CentralCritic, PPOConfig, pad_inputs

MAX_ROBOTS = 6
"""Robot slots of :class:`PressurePlateDirectEnv` (the largest team of the evaluation's sweep)."""


@dataclass(frozen=True)
class DaggerConfig:
    """The pressure plate's LD trainer (:func:`train_ld`)."""

    rounds: int = option(8, "DAgger rounds (round 0 follows the oracle)")
    episodes: int = option(4, "episodes collected per round")
    beta: float = option(0.5, "share of oracle choices executed in round 1, multiplied by itself each round")
    epochs: int = option(20, "passes over the aggregated labels after each round")
    batch: int = option(256, "team steps per minibatch")
    lr: float = option(1e-3, "Adam learning rate")
    robots: tuple = option((2, 3, 4), "team sizes drawn per episode")


def selection_loss(policy, inp, labels: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The imitation loss on ``labels (B, N)`` over ``valid (B, N)``, and the greedy hits ``(B, N)``.

    Mean cross-entropy of the selector plus the squared mean gain offset ``Δκ / κ_base``: the
    oracle's robots follow their goal with ``κ_base`` (the policies' ground gain), and the gain
    head shares the robot embedding that the selection loss moves, so without the term nothing
    holds its greedy ``Δκ`` near 0 (it stayed within ±1 of ``κ_base = 20`` in a run without it,
    but nothing guaranteed that).
    """
    h, e = policy.embed(inp)
    select, gain = policy.head.distributions(h, e, inp.path_mask)
    log_prob = select.log_prob(labels.clamp(min=0))
    m = valid.to(log_prob.dtype)
    hits = (select.probs.argmax(-1) == labels) & valid
    n = m.sum().clamp(min=1.0)
    return (-(log_prob * m).sum() + ((gain.mean / policy.head.kappa_base) ** 2 * m).sum()) / n, hits


def _pad_labels(rows: list[torch.Tensor], n: int, fill: int) -> torch.Tensor:
    out = torch.full((len(rows), n), fill, dtype=torch.long)
    for k, r in enumerate(rows):
        out[k, : len(r)] = r
    return out


def _at_goal(e: PressurePlateEnv) -> bool:
    """Every robot within ``goal_reach`` of the goal (the episode's success, as the evaluation reads it)."""
    return bool(np.linalg.norm(e.robot_positions() - e.layout.goal, axis=1).max() <= e.config.goal_reach)


def dagger_episode(env: PressurePlateModulatorEnv, policy, seed: int, beta: float, rng: np.random.Generator):
    """One episode executing, per robot and step, the oracle's choice with probability ``beta`` (where
    it is available) and else the learner's greedy one; returns ``(inputs, labels, valid, stats)``.

    ``valid`` marks robots that act and whose label is an available goal (a plate goal is not until
    the drone has charted the plate: the oracle then asks for a goal no policy can follow).
    """
    inp, done = env.reset(seed), False
    inputs, labels, valid, hits, info = [], [], [], 0, {}
    while not done:
        label = env.expert()
        with torch.no_grad():
            d = policy(inp, greedy=True)
        n = len(label)
        ok = inp.acting[0] & inp.path_mask[0, torch.arange(n), label]
        own = d.selection[0]
        take = ok & torch.as_tensor(rng.random(n) < beta)
        sel = torch.where(take, label, own)
        hits += int(((own == label) & ok).sum())
        inputs.append(inp)
        labels.append(label)
        valid.append(ok)
        step = Decision(action=d.action, log_prob=d.log_prob, entropy=d.entropy, selection=sel.view(1, n),
                        gain=d.gain)
        inp, _, done, info = env.step(step)
    counted = int(sum(int(v.sum()) for v in valid))
    stats = {"steps": len(inputs), "agreement": hits / max(counted, 1), "stage": info.get("stage", 0),
             "return": env.driver.episode_return, "robots": len(env.names.robots),
             "success": _at_goal(env.driver.env)}
    return inputs, labels, valid, stats


def train_ld(out, seed: int = 0, progress: bool = False, config: DaggerConfig | None = None,
             env: PressurePlateConfig | None = None) -> dict:
    """DAgger on the E.3 oracle into ``out`` (``model.pt``, ``curve.csv``); returns the training record.

    ``curve.csv`` has one row per round: team steps so far, the share of oracle choices executed,
    the learner's greedy agreement with the oracle on that round's states (before it is refitted
    on them), the round's mean stage fraction and successes, the fit's loss and training accuracy.
    """
    from tqdm import tqdm

    from wtfg.checkpoint import save_checkpoint

    config = config or DaggerConfig()
    if config.rounds < 1 or config.episodes < 1 or config.epochs < 1:
        raise ValueError(f"DAgger needs rounds, episodes and epochs >= 1, got {config.rounds}, {config.episodes}, "
                         f"{config.epochs}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    policy, env = modulator(), PressurePlateModulatorEnv(robots=config.robots, env=env)
    opt = torch.optim.Adam(policy.parameters(), lr=config.lr)
    rng, g = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    data_in, data_lab, data_ok, curve = [], [], [], []
    frames = episodes = 0
    t0 = time.perf_counter()
    for r in tqdm(range(config.rounds), desc="DAgger", disable=not progress):
        beta = 1.0 if r == 0 else config.beta ** r
        stats = []
        for _ in range(config.episodes):
            i, lab, ok, s = dagger_episode(env, policy.eval(), seed * 1_000_003 + episodes, beta, rng)
            data_in += i
            data_lab += lab
            data_ok += ok
            stats.append(s)
            frames += s["steps"]
            episodes += 1
        batch = pad_inputs(data_in)
        N = batch.robots.shape[1]
        labels, valid = _pad_labels(data_lab, N, 0), torch.stack([torch.nn.functional.pad(v, (0, N - len(v)))
                                                                  for v in data_ok])
        policy.train()
        for _ in range(config.epochs):
            total = hits = count = 0.0
            for idx in torch.randperm(len(data_in), generator=g).split(config.batch):
                loss, h = selection_loss(policy, batch.index(idx), labels[idx], valid[idx])
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
                opt.step()
                total += loss.item() * len(idx)
                hits += int(h.sum())
                count += int(valid[idx].sum())
        weighted = sum(s["steps"] * s["agreement"] for s in stats) / max(sum(s["steps"] for s in stats), 1)
        fractions = [1.0 if s["success"] else s["stage"] / 3 for s in stats]
        curve.append({"round": r, "frames": frames, "episodes": episodes, "beta": beta, "agreement": weighted,
                      "stage_fraction": float(np.mean(fractions)), "successes": sum(s["success"] for s in stats),
                      "loss": total / len(data_in), "train_accuracy": hits / max(count, 1),
                      "wall_s": time.perf_counter() - t0})
        with open(out / "curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(curve[0]))
            w.writeheader()
            w.writerows(curve)
    policy.eval()
    save_checkpoint(out / "model.pt", {"task": "pressure-plate", "method": "ld", "spec": {"kind": "modulator"},
                                       "state_dict": policy.state_dict()})
    return {"trainer": "dagger", "rounds": config.rounds, "frames": frames, "episodes": episodes,
            "labelled_robot_steps": int(sum(int(v.sum()) for v in data_ok)), "dagger": {
                k: list(v) if isinstance(v, tuple) else v for k, v in config.__dict__.items()},
            "final_agreement": curve[-1]["agreement"], "final_train_accuracy": curve[-1]["train_accuracy"]}


def _ld(out, seed: int, progress: bool) -> dict:
    return train_ld(out, seed, progress)


class PressurePlateDirectEnv:
    """Gymnasium-style single-agent view of the pressure plate for the end-to-end baselines.

    Observation: ``max_robots`` robot slots, each a robot's own flat observation (position,
    velocity, door, goal, LiDAR distances and hit IDs) and a 1 for a present robot (zeros for an
    empty slot), then the quadrotor's observation with its robot positions padded to
    ``max_robots``. Action: the quadrotor's then each slot's velocity, in units of the speeds
    (``2 + 2 max_robots``; empty slots are ignored). Reward: the env's team reward. At the end
    ``info`` holds the episode's metrics (``stage_fraction``, ``success``, ``stage``, ``steps``,
    ``return``).
    """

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

    @property
    def observation_size(self) -> int:
        """Length of the flat observation."""
        return self.max_robots * self.robot_size + self.quad_size

    @property
    def action_size(self) -> int:
        """Length of the action: the quadrotor's and every slot's velocity."""
        return 2 + 2 * self.max_robots

    def _flat(self, obs: dict) -> np.ndarray:
        e, M = self.env, self.max_robots
        out = np.zeros(self.observation_size, dtype=np.float32)
        for i, a in enumerate(e.robot_agents):
            k = i * self.robot_size
            out[k:k + self.robot_size - 1] = obs[a]
            out[k + self.robot_size - 1] = 1.0
        q, n = obs[QUADROTOR], len(e.robot_agents)
        k = M * self.robot_size
        out[k:k + 4] = q[:4]
        out[k + 4:k + 4 + 2 * n] = q[4:4 + 2 * n]
        out[k + 4 + 2 * M:] = q[4 + 2 * n:]
        return out

    def reset(self, seed=None):
        """Start an episode (team size drawn from ``robots`` by ``seed``); returns ``(observation, {})``."""
        n = self.robots[np.random.default_rng(seed).integers(len(self.robots))]
        self.env = self.envs[n]
        obs, _ = self.env.reset(seed=seed)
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
            success = _at_goal(e)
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
