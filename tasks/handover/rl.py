"""Handover RL: PPO on the joint two-arm selector (paper appendices B.2 and E, table ``tab:handover_rl_settings``).

Unlike the 2-D tasks, the handover's RL selector is one policy for both arms: the flattened
features of the two arms (:func:`~.learned.arm_inputs`, the LD selector's inputs) go through a
width-64 MLP (:class:`wtfg.modulator.JointSelector`) that gives one categorical per arm over that
arm's choices, and one critic gives a single value of the joint state. There are no per-robot
advantages and no gain head: the joint action's log-probability is the sum of the two arms', and
the chosen candidates are smoothed and scaled by the fixed :class:`~.controller.HandoverController`,
with the same gripper logic as AICON's and the LD selector's policies.

**Reward** (:func:`step_reward`, the paper lists its components but not their form; the form here
is ours). A potential ``Φ(s)`` on the true state, rewarded as ``γ Φ(s') − Φ(s)``
(potential-based shaping, which leaves the optimal policy of the sparse task unchanged):

* giver progress: ``−‖ee_g − grasp_g‖`` (reach), ``+grasp`` while the giver holds the object,
  ``+lift · min(h, 0.1)/0.1`` for the held object's height ``h`` above where it lay;
* transfer progress, once the object is held 5 cm up: ``+1 − min(d, 0.6)/0.6`` for the object's
  distance ``d`` to the nearer handover point beside the reference wall (where the scripted expert
  hands over), the same for the receiver's end-effector to its grasp point, and ``+1`` while the
  receiver holds the lifted object;

plus ``success_bonus`` on the success step and an obstacle penalty of ``obstacle`` per arm and step,
growing linearly from 0 at 5 cm from any active box to its full value at the box's surface.

On seed 100 the scripted expert's episode returns 11.0, the LD selector's 9.0 (both succeed) and
AICON's −2.1 (it grasps and lifts, and never hands over).

**Three departures from the paper's B.2.** As in the LD selector, each arm has an eighth choice,
"stay" (the controller's zero command: PPO has no other way to hold still while a gripper closes).
The three real paths' gradient norms enter on a log scale (:func:`scaled_log_norm`): raw, they lie
between about 10⁻¹² and 10⁻⁴, too small for a freshly initialised network to tell apart. And the
default selector carries a steepest-path prior (:class:`SteepestJointSelector`), as the search
modulator does; ``joint_selector(None)`` is the paper's plain selector.

**Budget.** The paper trains for 5·10⁶ environment steps (8 parallel environments);
:data:`HANDOVER_PPO` keeps the paper's settings
(learning rate 3·10⁻⁴ for actor and critic, γ 0.99, λ 0.95, clip 0.2, entropy 0.005, critic 0.5,
5 epochs, minibatches of 400, gradient clip 1) and takes batches of at least 2 000 steps (groups
of four episodes), and ``wtfg train handover --method rl`` runs :data:`ITERATIONS` iterations by
default. Episodes run in ``workers`` processes (:class:`SelectorEpisodes`); each episode's
sampling noise is seeded from the PPO generator in episode order, so the result does not depend on
the number of workers.

What each training run reached (from fresh weights, with and without the prior, and the shipped
model started from LD) is measured in results/README.md.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from wtfg.tasks.handover.candidates import CANDIDATE_NAMES
from wtfg.tasks.handover.expert import wall_handover_point
from wtfg.tasks.handover.layout import ARMS
from wtfg.tasks.handover.learned import CHOICES, FEATURES, STAY, arm_inputs

from wtfg.config import option
from wtfg.modulator import JointSelector, mlp
from wtfg.ppo import PPOConfig, clipped_surrogate, normalize_advantages, per_robot_gae

HANDOVER_PPO = PPOConfig(lr_policy=3e-4, lr_critic=3e-4, gamma=0.99, lam=0.95, clip=0.2, entropy_coef=0.005,
                         critic_coef=0.5, epochs=5, minibatch=400, frames_per_batch=2000, max_grad_norm=1.0)
"""Table ``tab:handover_rl_settings``, with batches of 2 000 steps (see the module docstring)."""
ITERATIONS = 30
"""Default PPO iterations of ``wtfg train handover --method rl`` (≈ 60 000 environment steps)."""
GROUP = 4
"""Episodes dispatched together (to the workers) while a batch fills; fixed, so results do not depend on workers."""
GRADIENT_NORMS = slice(4 * len(CANDIDATE_NAMES), 4 * len(CANDIDATE_NAMES) + 3)
"""Where :meth:`Candidates.features` puts the three real paths' gradient norms (after directions and mask)."""
STEEPEST_PRIOR = 20.0
"""Initial ``β`` of the steepest-path prior (:class:`SteepestJointSelector`)."""


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the handover reward (module docstring)."""

    reach: float = option(1.0, "per metre of giver end-effector distance to its grasp point")
    grasp: float = option(0.5, "potential while the giver holds the object")
    lift: float = option(1.0, "potential of the held object lifted 10 cm")
    transfer: float = option(1.0, "potential of the lifted object at the handover point")
    receiver: float = option(1.0, "potential of the receiver's end-effector at its grasp point (object lifted)")
    receiver_grasp: float = option(1.0, "potential while the receiver holds the lifted object")
    success_bonus: float = option(10.0, "reward on the success step")
    obstacle: float = option(0.01, "penalty per arm and step at an obstacle's surface")
    obstacle_margin: float = option(0.05, "distance [m] from a box where the obstacle penalty starts")


def handover_points(scenario) -> np.ndarray:
    """``(2, 3)`` the two handover points beside the reference wall, at carry height (the expert's, unjittered)."""
    return np.stack([wall_handover_point(scenario.obstacles[0], side) for side in (-1.0, 1.0)])


def potential(truth: dict, scenario, rest_z: float, config: RewardConfig = RewardConfig()) -> float:
    """``Φ(s)`` of a true state (``truth``: a frame's ground truth; ``rest_z``: the object's initial height)."""
    c = config
    ee, gp, obj = truth["ee_pos"], truth["grasp_points"], truth["object_pos"]
    giving, receiving = bool(truth["grasping"][0]), bool(truth["grasping"][1])
    phi = -c.reach * float(np.linalg.norm(ee[0] - gp[0]))
    h = float(obj[2] - rest_z) if (giving or receiving) else 0.0
    phi += c.grasp * giving + c.lift * min(max(h, 0.0), 0.1) / 0.1
    if h >= 0.05:
        d = float(np.min(np.linalg.norm(handover_points(scenario) - obj, axis=1)))
        phi += c.transfer * (1.0 - min(d, 0.6) / 0.6)
        phi += c.receiver * (1.0 - min(float(np.linalg.norm(ee[1] - gp[1])), 0.6) / 0.6)
        phi += c.receiver_grasp * receiving
    return phi


def obstacle_penalty(truth: dict, scenario, config: RewardConfig = RewardConfig()) -> float:
    """The obstacle term (≥ 0, subtracted) of a state: both arms' end-effectors against every active box."""
    c = config
    ee = np.asarray(truth["ee_pos"], float)
    return float(sum(c.obstacle * np.maximum(0.0, 1.0 - box.distance(ee) / c.obstacle_margin).sum()
                     for box in scenario.obstacles))


def step_reward(before: dict, after: dict, scenario, rest_z: float, gamma: float,
                config: RewardConfig = RewardConfig()) -> float:
    """Reward of the transition ``before → after`` (two frames' ground truth)."""
    r = gamma * potential(after, scenario, rest_z, config) - potential(before, scenario, rest_z, config)
    r -= obstacle_penalty(after, scenario, config)
    if bool(after["success"]):
        r += config.success_bonus
    return r


class SteepestJointSelector(JointSelector):
    """The :class:`JointSelector` with a steepest-path prior on its logits (beyond the paper's B.2).

    Each real candidate's logit gains ``β s_k``, where ``s_k`` is its gated gradient norm on the
    log scale of :func:`scaled_log_norm` (features ``GRADIENT_NORMS``) and ``β = exp(log_beta)``
    is learned, starting at ``steepest_prior``; nullspace candidates and "stay" gain nothing. With a
    large ``β`` the greedy choice is AICON's steepest path, so an untrained selector starts from
    AICON's behaviour (which reaches and grasps the object) and PPO has to learn only where
    deviating from it pays.
    """

    def __init__(self, steepest_prior: float):
        super().__init__(FEATURES, arms=len(ARMS), candidates=CHOICES, width=64)
        if not steepest_prior > 0:
            raise ValueError(f"steepest_prior must be positive (None: no prior), got {steepest_prior}")
        self.log_beta = nn.Parameter(torch.tensor(math.log(steepest_prior)))

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        out = super().logits(features)
        real = features[..., GRADIENT_NORMS]
        pad = real.new_zeros(*real.shape[:-1], CHOICES - real.shape[-1])
        return out + self.log_beta.exp() * torch.cat([real, pad], dim=-1)


def joint_selector(steepest_prior: float | None = STEEPEST_PRIOR) -> JointSelector:
    """A fresh RL selector: both arms' :data:`FEATURES` → one categorical over :data:`CHOICES` per arm.

    ``steepest_prior``: the initial ``β`` of :class:`SteepestJointSelector`; ``None``: the paper's
    plain selector.
    """
    if steepest_prior is None:
        return JointSelector(FEATURES, arms=len(ARMS), candidates=CHOICES, width=64)
    return SteepestJointSelector(steepest_prior)


class JointCritic(nn.Module):
    """The single value of the joint handover state (flattened two-arm features, width 64)."""

    def __init__(self, arm_features: int = FEATURES, arms: int = 2, width: int = 64):
        super().__init__()
        self.net = mlp([arms * arm_features, width, width, 1], nn.Tanh)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``features (B, arms, F)`` → ``(B,)``."""
        return self.net(features.flatten(1)).squeeze(-1)


def scaled_log_norm(norms: np.ndarray) -> np.ndarray:
    """Gradient norms on a log scale: ``log10(max(n, 1e-12)) / 12 + 1`` (0 for a vanished path, 1 at norm 1)."""
    return np.log10(np.maximum(np.asarray(norms, float), 1e-12)) / 12.0 + 1.0


def joint_inputs(graph, result) -> tuple[torch.Tensor, torch.Tensor, list]:
    """``(features (2, FEATURES), mask (2, CHOICES), candidates per arm)`` of both arms at a graph step."""
    xs, ms, cands = [], [], []
    for i in range(len(ARMS)):
        x, mask, cand = arm_inputs(graph, result, i)
        x = x.copy()
        x[GRADIENT_NORMS] = scaled_log_norm(x[GRADIENT_NORMS])
        xs.append(x)
        ms.append(mask)
        cands.append(cand)
    return (torch.as_tensor(np.stack(xs), dtype=torch.float32), torch.as_tensor(np.stack(ms)), cands)


class JointSelectorPolicy:
    """A :class:`JointSelector` as a handover action rule: greedy, or sampling (training) with a generator.

    While sampling it keeps the episode's inputs and choices (``features``, ``masks``, ``actions``)
    for PPO; ``records`` holds the per-step :class:`~.policies.StepRecord` the run log wants.
    """

    def __init__(self, model: JointSelector, *, greedy: bool = True, generator: torch.Generator | None = None,
                 controller=None):
        from wtfg.tasks.handover.controller import HandoverController

        self.model, self.greedy, self.generator = model.eval(), greedy, generator
        self.controller = HandoverController(controller)
        self.reset()

    def reset(self, frame=None) -> None:
        """Start an episode (``frame``: its first frame, unused)."""
        self.controller.reset()
        self.records, self.features, self.masks, self.actions = [], [], [], []

    def __call__(self, graph, result, previous):
        from wtfg.tasks.handover.graph import name
        from wtfg.tasks.handover.policies import StepRecord

        x, mask, cands = joint_inputs(graph, result)
        with torch.no_grad():
            dist = self.model(x.unsqueeze(0), mask.unsqueeze(0))
            if self.greedy:
                a = dist.probs.argmax(-1)[0]
            else:
                u = torch.rand(dist.probs.shape[:-1], generator=self.generator)
                a = torch.searchsorted(dist.probs.cumsum(-1), u.unsqueeze(-1), right=True).squeeze(-1)[0]
                a = a.clamp(max=CHOICES - 1)
        self.features.append(x)
        self.masks.append(mask)
        self.actions.append(a)
        rec = StepRecord(result.step)
        out = {}
        for i, arm in enumerate(ARMS):
            k = int(a[i])
            choice = None if k == STAY or not bool(cands[i].valid.any()) else k
            out[name("disp", arm)] = self.controller.displacement(cands[i], choice)
            out[name("grip", arm)] = self.controller.grip(result, arm)
            rec.candidates[arm], rec.choice[arm] = cands[i], choice
            rec.commands[arm] = out[name("disp", arm)].numpy()
        self.records.append(rec)
        return out


# -- episodes, in this process or in workers ------------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(env_config=None) -> None:
    """This process's :class:`~.episodes.HandoverEpisodes` (its env and graphs are built once, at first use)."""
    from wtfg.tasks.handover.config import EnvConfig
    from wtfg.tasks.handover.episodes import HandoverEpisodes

    torch.set_num_threads(1)
    _WORKER["episodes"] = HandoverEpisodes({"env": env_config or EnvConfig()})


def play_episode(state_dict: dict, seed: int, sample_seed: int, *, episodes=None,
                 gamma: float = HANDOVER_PPO.gamma, reward: RewardConfig = RewardConfig()) -> dict:
    """One sampled episode of the selector with weights ``state_dict`` on scenario ``seed``.

    ``episodes``: the :class:`~.episodes.HandoverEpisodes` to play on (default: this worker's).
    Returns ``features (T+1, 2, F)``, ``masks (T+1, 2, K)`` (the last: the state after the last
    action, for bootstrapping), ``actions (T, 2)``, ``rewards (T,)``, ``terminated``, ``success``,
    ``grasped`` (the giver held the object at some step), ``steps``.
    """
    from wtfg.episodes import play

    eps = episodes if episodes is not None else _WORKER["episodes"]
    model = joint_selector()
    model.load_state_dict(state_dict)
    policy = JointSelectorPolicy(model, greedy=False, generator=torch.Generator().manual_seed(int(sample_seed)))
    ep = play(eps, policy, int(seed))
    rollout, graph = ep.rollout, eps.graph(int(seed))
    frames = rollout.frames
    T = len(policy.actions)
    if len(frames) != T + 1:
        raise RuntimeError(f"handover RL episode: {len(frames)} frames for {T} actions; expected one more frame")
    last_x, last_m, _ = joint_inputs(graph, rollout.results[-1])
    scenario = eps.driver.info["scenario"]
    rest_z = float(frames[0].ground_truth["object_pos"][2])
    rewards = [step_reward(frames[t].ground_truth, frames[t + 1].ground_truth, scenario, rest_z, gamma, reward)
               for t in range(T)]
    if not all(math.isfinite(r) for r in rewards):
        raise FloatingPointError(f"handover RL episode {seed}: a non-finite reward")
    success = bool(ep.metrics["success"])
    return {"features": torch.stack(policy.features + [last_x]), "masks": torch.stack(policy.masks + [last_m]),
            "actions": torch.stack(policy.actions), "rewards": torch.tensor(rewards, dtype=torch.float32),
            "terminated": success, "success": success, "grasped": bool(ep.metrics["giver_grasped"]), "steps": T}


def _play_in_worker(args) -> dict:
    state_dict, seed, sample_seed, gamma, reward = args
    return play_episode(state_dict, seed, sample_seed, gamma=gamma, reward=reward)


class SelectorEpisodes:
    """Where :class:`JointPPO` plays its episodes: ``workers`` processes, each with its own
    :class:`~.episodes.HandoverEpisodes` (environment and graphs).

    ``env_config``: the environment (default: the training distribution, :class:`~.env.EnvConfig`).
    Use as a context manager (or call :meth:`close`) so the worker processes end.
    """

    def __init__(self, workers: int | None = None, reward: RewardConfig = RewardConfig(), env_config=None,
                 gamma: float = HANDOVER_PPO.gamma):
        self.workers = max(1, int(workers or os.cpu_count() or 1))
        self.reward, self.env_config, self.gamma = reward, env_config, float(gamma)
        self._pool = None
        self._local = None  # the HandoverEpisodes of this process (workers == 1)

    def play(self, state_dict: dict, seeds: list[int], sample_seeds: list[int]) -> list[dict]:
        """One sampled episode of the selector per seed, in seed order."""
        return self.map(_play_in_worker, [(state_dict, s, z, self.gamma, self.reward)
                                          for s, z in zip(seeds, sample_seeds)])

    def map(self, fn, jobs: list) -> list:
        """``[fn(job) for job in jobs]`` in the workers (``fn`` a module-level function playing on
        ``_WORKER["episodes"]``; a job and its result must pickle)."""
        if self.workers == 1:
            if self._local is None:
                _worker_init(self.env_config)
                self._local = _WORKER["episodes"]
            _WORKER["episodes"] = self._local
            return [fn(job) for job in jobs]
        if self._pool is None:
            from wtfg.workers import process_pool

            self._pool = process_pool(self.workers, _worker_init, (self.env_config,))
        return list(self._pool.map(fn, jobs))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        if self._local is not None:
            self._local.close()
            self._local = None
            _WORKER.pop("episodes", None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# -- starting from the LD selector ----------------------------------------------------------------------------

DISTILL_EPISODES = 16
"""LD episodes whose decisions :func:`distill_ld` fits the joint selector to."""


class _DecisionRecorder:
    """Wraps the LD :class:`~.learned.SelectorPolicy`: records the joint inputs and its decision per arm."""

    def __init__(self, policy):
        self.policy, self.features, self.masks, self.labels = policy, [], [], []

    @property
    def records(self):
        return self.policy.records

    def reset(self, frame=None) -> None:
        self.policy.reset(frame)

    def __call__(self, graph, result, previous):
        x, m, _ = joint_inputs(graph, result)
        out = self.policy(graph, result, previous)
        choice = self.policy.records[-1].choice
        self.features.append(x)
        self.masks.append(m)
        self.labels.append(torch.tensor([STAY if choice[a] is None else int(choice[a]) for a in ARMS]))
        return out


def _ld_in_worker(args) -> dict:
    """One greedy episode of the LD selector (weights ``state_dict``) on scenario ``seed``: its decisions."""
    from wtfg.tasks.handover.learned import SelectorPolicy, selector

    from wtfg.episodes import play

    state_dict, seed = args
    model = selector()
    model.load_state_dict(state_dict)
    rec = _DecisionRecorder(SelectorPolicy(model))
    ep = play(_WORKER["episodes"], rec, int(seed), keep=False)
    return {"features": torch.stack(rec.features), "masks": torch.stack(rec.masks), "labels": torch.stack(rec.labels),
            "success": bool(ep.metrics["success"])}


def fit_joint(model: JointSelector, features, masks, labels, *, epochs: int = 100, lr: float = 1e-3,
              batch: int = 256, seed: int = 0) -> float:
    """Fit ``model`` to hard per-arm ``labels (S, 2)`` by cross-entropy (Adam); returns the final mean loss."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    total = float("nan")
    for _ in range(epochs):
        total, n = 0.0, 0
        for idx in torch.randperm(len(labels), generator=g).split(batch):
            loss = -model(features[idx], masks[idx]).log_prob(labels[idx]).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total, n = total + loss.item() * len(idx), n + len(idx)
        total /= max(n, 1)
    model.eval()
    return total


def distill_ld(model: JointSelector, ld_checkpoint, episodes: SelectorEpisodes, seeds: list[int],
               seed: int = 0) -> dict:
    """Fit ``model`` to the LD selector's greedy decisions on its own episodes; returns a record.

    The last fifth of the episodes is held out: ``agreement`` is the share of arm-steps there where
    the fitted selector's greedy choice is LD's.
    """
    from wtfg.tasks.handover.learned import selector

    from wtfg.models import load_policy

    ld = load_policy(selector, "handover", "ld", ld_checkpoint)
    eps = episodes.map(_ld_in_worker, [(ld.state_dict(), s) for s in seeds])
    held = max(1, len(eps) // 5)
    fit, val = eps[:-held], eps[-held:]

    def cat(key, part):
        return torch.cat([e[key] for e in part])

    loss = fit_joint(model, cat("features", fit), cat("masks", fit), cat("labels", fit), seed=seed)
    with torch.no_grad():
        greedy = model(cat("features", val), cat("masks", val)).probs.argmax(-1)
    return {"init": str(ld_checkpoint), "distill_episodes": len(eps), "ld_successes": sum(e["success"] for e in eps),
            "distill_steps": int(sum(len(e["labels"]) for e in eps)), "fit_loss": loss,
            "held_out_agreement": float((greedy == cat("labels", val)).float().mean())}


@dataclass
class JointBatch:
    """One PPO batch of joint decisions."""

    features: torch.Tensor
    masks: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    advantages: torch.Tensor
    targets: torch.Tensor
    episode_returns: list
    successes: list
    grasps: list

    @property
    def metrics(self) -> dict:
        """Per-batch figures for the training curve: success and giver-grasp rates of the sampled episodes."""
        n = max(len(self.successes), 1)
        return {"success_rate": sum(self.successes) / n, "grasp_rate": sum(self.grasps) / n}


class JointPPO:
    """PPO for the :class:`JointSelector` and its :class:`JointCritic` (one optimiser, as Stable-Baselines3's).

    The same interface as :class:`wtfg.ppo.PPO` for :func:`wtfg.training.train` (collect, update,
    state dicts), so curves, checkpoints and resume come from the same loop.
    """

    def __init__(self, selector: JointSelector, critic: JointCritic, config: PPOConfig = HANDOVER_PPO):
        self.selector, self.critic, self.config = selector, critic, config
        self.optimizer = torch.optim.Adam([{"params": selector.parameters(), "lr": config.lr_policy},
                                           {"params": critic.parameters(), "lr": config.lr_critic}])
        self.updates = 0  # update() calls so far (the critic warm-up counts them)

    def state_dict(self) -> dict:
        return {"selector": self.selector.state_dict(), "critic": self.critic.state_dict(),
                "optimizer": self.optimizer.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.selector.load_state_dict(state["selector"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state.get("updates", 0))

    @torch.no_grad()
    def collect(self, episodes: SelectorEpisodes, frames: int, seeds, generator: torch.Generator) -> JointBatch:
        """Play groups of :data:`GROUP` episodes until at least ``frames`` decisions are collected."""
        cfg = self.config
        state = {k: v.clone() for k, v in self.selector.state_dict().items()}
        F, M, A, LP, ADV, TG, returns, successes, grasps = [], [], [], [], [], [], [], [], []
        n = 0
        while n < frames:
            group = [next(seeds) for _ in range(GROUP)]
            sample = [int(torch.randint(0, 2**62, (), generator=generator)) for _ in group]
            for ep in episodes.play(state, group, sample):
                T = ep["steps"]
                x, m = ep["features"], ep["masks"]
                values = self.critic(x)  # a terminal state's value is not used: per_robot_gae masks it
                dones = torch.zeros(T)
                dones[-1] = float(ep["terminated"])
                adv, tg = per_robot_gae(ep["rewards"].view(T, 1), values, dones, torch.ones(T, 1, dtype=torch.bool),
                                        cfg.gamma, cfg.lam)
                LP.append(self.selector(x[:T], m[:T]).log_prob(ep["actions"]).sum(-1))
                F.append(x[:T])
                M.append(m[:T])
                A.append(ep["actions"])
                ADV.append(adv[:, 0])
                TG.append(tg)
                returns.append(float(ep["rewards"].sum()))
                successes.append(ep["success"])
                grasps.append(ep["grasped"])
                n += T
        return JointBatch(torch.cat(F), torch.cat(M), torch.cat(A), torch.cat(LP), torch.cat(ADV), torch.cat(TG),
                          returns, successes, grasps)

    def update(self, batch: JointBatch, generator: torch.Generator) -> dict:
        """``epochs`` passes of clipped-surrogate minibatch updates; returns mean losses.

        During the first ``critic_warmup`` calls only the critic is fitted (for a selector started
        from trained weights, which a fresh critic's advantages would otherwise steer).
        """
        cfg = self.config
        fit_policy = self.updates >= cfg.critic_warmup
        n, stats, k = len(batch.actions), {"policy_loss": 0.0, "critic_loss": 0.0, "entropy": 0.0}, 0
        ones = torch.ones(n, 1, dtype=torch.bool)
        self.selector.train()
        for _ in range(cfg.epochs):
            for idx in torch.randperm(n, generator=generator).split(cfg.minibatch):
                dist = self.selector(batch.features[idx], batch.masks[idx])
                lp = dist.log_prob(batch.actions[idx]).sum(-1, keepdim=True)
                adv = normalize_advantages(batch.advantages[idx].unsqueeze(1), ones[idx])
                policy_loss = clipped_surrogate(lp, batch.log_probs[idx].unsqueeze(1), adv, ones[idx], cfg.clip)
                entropy = dist.entropy().sum(-1).mean()
                critic_loss = ((self.critic(batch.features[idx]) - batch.targets[idx]) ** 2).mean()
                loss = cfg.critic_coef * critic_loss
                if fit_policy:
                    loss = loss + policy_loss - cfg.entropy_coef * entropy
                if not torch.isfinite(loss):
                    raise FloatingPointError("handover PPO: the loss became non-finite")
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(list(self.selector.parameters()) + list(self.critic.parameters()),
                                         cfg.max_grad_norm)
                self.optimizer.step()
                stats["policy_loss"] += policy_loss.item()
                stats["critic_loss"] += critic_loss.item()
                stats["entropy"] += entropy.item()
                k += 1
        self.selector.eval()
        self.updates += 1
        return {key: v / max(k, 1) for key, v in stats.items()}


def train_rl(out, seed: int = 0, progress: bool = False, *, iterations: int | None = None,
             config: PPOConfig = HANDOVER_PPO, workers: int | None = None, env_config=None, init=None,
             distill_episodes: int = DISTILL_EPISODES) -> dict:
    """PPO on the joint selector into ``out`` (resuming a run there); writes ``out/model.pt``; returns a record.

    ``workers``: episode processes (default: every core); ``env_config``: the training environment
    (default: the training distribution). ``init``: an LD selector's ``model.pt``; PPO then starts
    from the joint selector fitted to its decisions (:func:`distill_ld`, on ``distill_episodes``
    episodes of seeds ``1000·seed + 500 + i``, recorded in ``out/distill.json``) instead of fresh
    weights.
    """
    import json

    from wtfg.checkpoint import save_checkpoint
    from wtfg.training import train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    selector = joint_selector()
    ppo = JointPPO(selector, JointCritic(), config)
    record = {}
    with SelectorEpisodes(workers, env_config=env_config, gamma=config.gamma) as episodes:
        if init is not None:
            if (out / "checkpoint.pt").exists():  # resuming: the checkpoint holds the weights
                record = json.loads((out / "distill.json").read_text())
            else:
                if progress:
                    print(f"handover rl: fitting the joint selector to {init} on {distill_episodes} episodes",
                          flush=True)
                seeds = [1000 * seed + 500 + i for i in range(distill_episodes)]
                record = distill_ld(selector, init, episodes, seeds, seed)
                (out / "distill.json").write_text(json.dumps(record, indent=2))
        curve = train(ppo, episodes, iterations or ITERATIONS, out, seed=seed, progress=progress)
    save_checkpoint(out / "model.pt", {"task": "handover", "method": "rl", "spec": {"kind": "modulator"},
                                       "state_dict": selector.state_dict()})
    last = curve[-1] if curve else {}
    return {"iterations": len(curve), "frames": int(last.get("frames", 0)), "episodes": int(last.get("episodes", 0)),
            "final_mean_return": float(last.get("mean_return", float("nan"))), "workers": episodes.workers, **record}
