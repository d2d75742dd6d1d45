"""End-to-end baselines: direct-action PPO policies on flattened observations (paper section 5).

The comparison the paper draws: the same rewards, terminations and budget, but the policy maps
raw observations straight to actions, with no world factor. Four encoders of the recent
observation history (``window`` steps, the oldest repeated at an episode's start):

* ``mlp`` — the flattened window through a two-layer MLP;
* ``rnn`` — a GRU over the window;
* ``mamba`` — a selective state-space block (Mamba's S6 recurrence: input-dependent step
  ``Δ_t``, input and output matrices ``B_t``, ``C_t``, ``h_t = exp(Δ_t A) h_{t−1} + Δ_t B_t u_t``),
  written in plain torch so no CUDA kernels are needed;
* ``transformer`` — a causal transformer encoder over the window with learned positions.

Each gives a Gaussian over the actions (state-independent log-std) and, with its own encoder, a
value. :class:`DirectPPO` trains them on a Gymnasium-style single-agent environment with the
same GAE and clipped surrogate as :mod:`wtfg.ppo` (one "robot").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from wtfg.modulator import mlp
from wtfg.ppo import PPOConfig, clipped_surrogate, normalize_advantages, per_robot_gae

KINDS = ("mlp", "rnn", "mamba", "transformer")


class SelectiveSSM(nn.Module):
    """One Mamba block (S6 selective scan, causal depthwise convolution, SiLU gate), sequential scan.

    ``(B, T, D) → (B, T, D)``.
    """

    def __init__(self, dim: int, *, state: int = 8, expand: int = 2, conv: int = 4):
        super().__init__()
        inner = expand * dim
        self.in_proj = nn.Linear(dim, 2 * inner)
        self.conv = nn.Conv1d(inner, inner, conv, groups=inner, padding=conv - 1)
        self.delta = nn.Linear(inner, inner)
        self.B, self.C = nn.Linear(inner, state, bias=False), nn.Linear(inner, state, bias=False)
        self.A_log = nn.Parameter(torch.log(torch.arange(1, state + 1, dtype=torch.float32)).repeat(inner, 1))
        self.D = nn.Parameter(torch.ones(inner))
        self.out_proj = nn.Linear(inner, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        T = x.shape[1]
        u, z = self.in_proj(x).chunk(2, dim=-1)
        u = nn.functional.silu(self.conv(u.transpose(1, 2))[..., :T].transpose(1, 2))  # causal: drop the tail
        delta = nn.functional.softplus(self.delta(u))  # (B, T, E)
        A = -torch.exp(self.A_log)  # (E, N)
        Bt, Ct = self.B(u), self.C(u)  # (B, T, N)
        h = x.new_zeros(x.shape[0], u.shape[2], A.shape[1])
        ys = []
        for t in range(T):
            h = torch.exp(delta[:, t, :, None] * A) * h + delta[:, t, :, None] * Bt[:, t, None, :] * u[:, t, :, None]
            ys.append((h * Ct[:, t, None, :]).sum(-1) + self.D * u[:, t])
        y = torch.stack(ys, dim=1) * nn.functional.silu(z)
        return self.out_proj(y)


class HistoryEncoder(nn.Module):
    """``(B, W, F)`` observation windows → ``(B, H)`` features, by one of :data:`KINDS`."""

    def __init__(self, kind: str, obs_dim: int, window: int, hidden: int = 64):
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"unknown end-to-end encoder {kind!r}; choose one of {', '.join(KINDS)}")
        self.kind, self.window = kind, window
        if kind == "mlp":
            self.net = mlp([obs_dim * window, hidden, hidden], nn.Tanh)
        elif kind == "rnn":
            self.net = nn.GRU(obs_dim, hidden, batch_first=True)
        else:
            self.embed = nn.Linear(obs_dim, hidden)
            if kind == "mamba":
                self.net = SelectiveSSM(hidden)
            else:
                self.position = nn.Parameter(torch.zeros(window, hidden))
                self.net = nn.TransformerEncoderLayer(hidden, nhead=4, dim_feedforward=2 * hidden, dropout=0.0,
                                                      batch_first=True)
                self.register_buffer("causal", nn.Transformer.generate_square_subsequent_mask(window))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.kind == "mlp":
            return self.net(obs.flatten(1))
        if self.kind == "rnn":
            return self.net(obs)[1][-1]
        x = self.embed(obs)
        if self.kind == "mamba":
            return self.net(x)[:, -1]
        return self.net(x + self.position, src_mask=self.causal, is_causal=True)[:, -1]


class DirectPolicy(nn.Module):
    """Actor and critic of an end-to-end baseline (separate encoders of the same kind)."""

    def __init__(self, kind: str, obs_dim: int, action_dim: int, *, window: int = 8, hidden: int = 64,
                 init_std: float = 0.5):
        super().__init__()
        self.kind, self.window = kind, window
        self.actor = nn.Sequential(HistoryEncoder(kind, obs_dim, window, hidden), nn.Linear(hidden, action_dim))
        self.critic = nn.Sequential(HistoryEncoder(kind, obs_dim, window, hidden), nn.Linear(hidden, 1))
        self.log_std = nn.Parameter(torch.full((action_dim,), math.log(init_std)))

    def distribution(self, windows: torch.Tensor) -> Normal:
        return Normal(self.actor(windows), self.log_std.exp())

    def value(self, windows: torch.Tensor) -> torch.Tensor:
        return self.critic(windows).squeeze(-1)


class History:
    """The last ``window`` observations, the first one repeated until the window fills."""

    def __init__(self, window: int):
        self.window, self.items = window, []

    def reset(self, obs) -> torch.Tensor:
        self.items = [torch.as_tensor(np.asarray(obs, dtype=np.float32))] * self.window
        return self.tensor()

    def push(self, obs) -> torch.Tensor:
        self.items = self.items[1:] + [torch.as_tensor(np.asarray(obs, dtype=np.float32))]
        return self.tensor()

    def tensor(self) -> torch.Tensor:
        return torch.stack(self.items)


@dataclass
class _Batch:
    windows: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    advantages: torch.Tensor
    targets: torch.Tensor
    episode_returns: list
    metrics: dict


def episode_rates(finals: list[dict]) -> dict:
    """``{"KEY_rate": share}`` of every yes/no entry that all episodes' final ``info`` carry (``success`` …)."""
    if not finals:
        return {}
    keys = [k for k, v in finals[0].items() if isinstance(v, (bool, np.bool_))]
    return {f"{k}_rate": float(np.mean([bool(f[k]) for f in finals])) for k in keys
            if all(isinstance(f.get(k), (bool, np.bool_)) for f in finals)}


class DirectPPO:
    """PPO for a :class:`DirectPolicy` on a Gymnasium-style env (``reset(seed=)``, ``step(action)``)."""

    def __init__(self, policy: DirectPolicy, config: PPOConfig | None = None):
        self.policy, self.config = policy, config or PPOConfig()
        actor = list(policy.actor.parameters()) + [policy.log_std]
        self.actor_opt = torch.optim.Adam(actor, lr=self.config.lr_policy)
        self.critic_opt = torch.optim.Adam(policy.critic.parameters(), lr=self.config.lr_critic)

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])

    @torch.no_grad()
    def act(self, window: torch.Tensor, *, greedy: bool = False, generator=None) -> np.ndarray:
        d = self.policy.distribution(window.unsqueeze(0))
        a = d.mean if greedy else d.mean + d.stddev * torch.randn(d.mean.shape, generator=generator)
        return a[0].numpy()

    @torch.no_grad()
    def collect(self, env, frames: int, seeds, generator: torch.Generator) -> _Batch:
        cfg, hist = self.config, History(self.policy.window)
        W, A, LP, ADV, TG, returns, finals = [], [], [], [], [], [], []
        while len(W) < frames:
            obs, _ = env.reset(seed=next(seeds))
            window, done, rewards, values, dones, ret = hist.reset(obs), False, [], [], [], 0.0
            while not done:
                d = self.policy.distribution(window.unsqueeze(0))
                a = d.mean + d.stddev * torch.randn(d.mean.shape, generator=generator)
                W.append(window)
                A.append(a[0])
                LP.append(d.log_prob(a).sum(-1)[0])
                values.append(self.policy.value(window.unsqueeze(0))[0])
                obs, r, terminated, truncated, info = env.step(a[0].numpy())
                done = bool(terminated or truncated)
                rewards.append(float(r))
                ret += float(r)
                window = hist.push(obs)
                dones.append(float(terminated))
            # bootstrap a truncated episode from its last state, not a terminated one
            values.append(torch.zeros(()) if terminated else self.policy.value(window.unsqueeze(0))[0])
            T = len(rewards)
            adv, tg = per_robot_gae(torch.tensor(rewards).view(T, 1), torch.stack(values),
                                    torch.tensor(dones), torch.ones(T, 1, dtype=torch.bool), cfg.gamma, cfg.lam)
            ADV.extend(adv[:, 0])
            TG.extend(tg)
            returns.append(ret)
            finals.append(info)
        return _Batch(torch.stack(W), torch.stack(A), torch.stack(LP), torch.stack(ADV), torch.stack(TG), returns,
                      episode_rates(finals))

    def update(self, batch: _Batch, generator: torch.Generator) -> dict:
        cfg = self.config
        n, stats, k = len(batch.actions), {"policy_loss": 0.0, "critic_loss": 0.0, "entropy": 0.0}, 0
        ones = torch.ones(n, 1, dtype=torch.bool)
        for _ in range(cfg.epochs):
            for idx in torch.randperm(n, generator=generator).split(cfg.minibatch):
                d = self.policy.distribution(batch.windows[idx])
                lp = d.log_prob(batch.actions[idx]).sum(-1, keepdim=True)
                adv = normalize_advantages(batch.advantages[idx].unsqueeze(1), ones[idx])
                policy_loss = clipped_surrogate(lp, batch.log_probs[idx].unsqueeze(1), adv, ones[idx], cfg.clip)
                entropy = d.entropy().sum(-1).mean()
                critic_loss = ((self.policy.value(batch.windows[idx]) - batch.targets[idx]) ** 2).mean()
                loss = policy_loss - cfg.entropy_coef * entropy + cfg.critic_coef * critic_loss
                self.actor_opt.zero_grad()
                self.critic_opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
                self.actor_opt.step()
                self.critic_opt.step()
                stats["policy_loss"] += policy_loss.item()
                stats["critic_loss"] += critic_loss.item()
                stats["entropy"] += entropy.item()
                k += 1
        return {key: v / max(k, 1) for key, v in stats.items()}
