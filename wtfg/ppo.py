"""PPO for the task factor, with per-robot credit assignment (paper appendix E.1).

The critic is centralised — one value ``V(s)`` per team state — but every robot gets its own
advantage and its own importance ratio:

``δ_r^t = R_r^t + γ V(s^{t+1}) (1 − d^t) − V(s^t)``,  ``A_r^t = Σ_ℓ (γλ)^ℓ δ_r^{t+ℓ}``,
value target ``V̂^t = (1/N) Σ_r (A_r^t + V(s^t))`` over the active robots,

``L = −(1/B) Σ_b Σ_r min(ρ_r A_r, clip(ρ_r, 1 − ε, 1 + ε) A_r)``,  ``ρ_r = π(a_r | s) / π_old(a_r | s)``,

with advantages normalised over the batch's active slots. The plumbing is plain torch in one
file (CleanRL's habit): the per-robot terms are what matters and they are a few lines each.
Environments follow :class:`ModulatorEnv`; teams of different sizes are padded and masked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch
from torch import nn

from wtfg.config import option
from wtfg.modulator import Decision, ModulatorInput, mlp


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: the paper's table ``tab:hyperparams``)."""

    lr_policy: float = option(3e-4, "policy learning rate")
    lr_critic: float = option(9e-4, "critic learning rate")
    gamma: float = option(0.99, "discount factor")
    lam: float = option(0.95, "GAE parameter lambda")
    clip: float = option(0.2, "PPO clip ratio epsilon")
    entropy_coef: float = option(1e-3, "entropy coefficient")
    critic_coef: float = option(0.5, "critic loss coefficient")
    epochs: int = option(5, "epochs per batch")
    minibatch: int = option(400, "minibatch size (team steps)")
    frames_per_batch: int = option(6400, "environment steps collected per PPO iteration")
    max_grad_norm: float = option(1.0, "gradient norm clip")
    critic_warmup: int = option(0, "first iterations that fit only the critic, the policy held (for a policy "
                                "started from trained weights, whose first updates a fresh critic would steer)")


def per_robot_gae(rewards, values, dones, robot_mask, gamma: float, lam: float):
    """Per-robot GAE against a shared value baseline.

    Args:
        rewards: ``(T, N)`` per-robot rewards.
        values: ``(T + 1,)`` centralised values ``V(s^0..s^T)`` (the last one bootstraps).
        dones: ``(T,)`` shared done flags (1 where the episode ended at step ``t``).
        robot_mask: ``(T, N)`` active robot slots.

    Returns:
        ``(advantages (T, N), value_targets (T,))``; inactive slots get advantage 0.
    """
    T, N = rewards.shape
    if values.shape != (T + 1,) or dones.shape != (T,) or robot_mask.shape != (T, N):
        raise ValueError(f"per_robot_gae: shapes rewards {tuple(rewards.shape)}, values {tuple(values.shape)}, "
                         f"dones {tuple(dones.shape)}, mask {tuple(robot_mask.shape)} do not agree")
    mask = robot_mask.to(rewards.dtype)
    adv = torch.zeros_like(rewards)
    running = torch.zeros(N, dtype=rewards.dtype)
    for t in reversed(range(T)):
        live = 1.0 - dones[t].to(rewards.dtype)
        delta = rewards[t] + gamma * values[t + 1] * live - values[t]
        running = delta + gamma * lam * live * running
        adv[t] = running * mask[t]
    targets = (adv * mask).sum(1) / mask.sum(1).clamp(min=1.0) + values[:-1]
    return adv, targets


def normalize_advantages(adv: torch.Tensor, mask: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Zero mean, unit variance over the active slots; inactive slots stay 0."""
    m = mask.to(adv.dtype)
    n = m.sum().clamp(min=1.0)
    mean = (adv * m).sum() / n
    var = (((adv - mean) * m) ** 2).sum() / n
    return (adv - mean) / torch.sqrt(var + eps) * m


def clipped_surrogate(log_prob, old_log_prob, adv, mask, clip: float) -> torch.Tensor:
    """``−(1/B) Σ_b Σ_r min(ρ A, clip(ρ, 1 − ε, 1 + ε) A)`` over the active robots (``(B, N)`` inputs)."""
    ratio = torch.exp(log_prob - old_log_prob)
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    return -(surrogate * mask.to(adv.dtype)).sum(1).mean()


class ModulatorEnv(Protocol):
    """A task seen by the task factor: per-robot observations in, per-robot decisions out."""

    def reset(self, seed: int) -> ModulatorInput:
        """Start an episode; returns a batch of one team."""

    def step(self, decision: Decision) -> tuple[ModulatorInput, torch.Tensor, bool, bool, dict]:
        """Apply the decision; returns the next observation, rewards ``(N,)``, terminated, truncated, info.

        As in Gymnasium: ``terminated`` — the task ended (no value after it); ``truncated`` — the
        episode was cut off (by the step limit): PPO bootstraps from the critic's value there.
        """


def padded_actions(policy, actions: list[torch.Tensor], robots: int, paths: int) -> torch.Tensor:
    """Team steps' actions ``(N_k, A_k)`` → ``(B, robots, A)`` in the layout of the batch :func:`pad_inputs` makes
    (``paths`` its path count): the policy head's own padding where its action's layout depends on the path
    count (:meth:`wtfg.modulator.AdmissibleHead.pad_actions`), else zeros after each step's columns."""
    pad = getattr(getattr(policy, "head", None), "pad_actions", None)
    if pad is not None:
        return pad(actions, robots, paths)
    out = torch.zeros(len(actions), robots, max(a.shape[-1] for a in actions))
    for k, a in enumerate(actions):
        out[k, : a.shape[0], : a.shape[1]] = a
    return out


def pad_inputs(inputs: list[ModulatorInput]) -> ModulatorInput:
    """Stack single-team inputs of different team sizes / path counts into one padded, masked batch."""
    N = max(i.robots.shape[1] for i in inputs)
    P = max(i.paths.shape[2] for i in inputs)

    def pad(x, dims):
        shape = list(x.shape)
        for d, size in dims.items():
            shape[d] = size
        out = x.new_zeros(shape)
        out[tuple(slice(0, s) for s in x.shape)] = x
        return out

    return ModulatorInput(
        robots=torch.cat([pad(i.robots, {1: N}) for i in inputs]),
        context=torch.cat([i.context for i in inputs]),
        paths=torch.cat([pad(i.paths, {1: N, 2: P}) for i in inputs]),
        robot_mask=torch.cat([pad(i.robot_mask, {1: N}) for i in inputs]),
        path_mask=torch.cat([pad(i.path_mask, {1: N, 2: P}) for i in inputs]),
    )


class CentralCritic(nn.Module):
    """``V(s)``: robot and context encoders, masked mean over robots, an MLP to one value."""

    def __init__(self, robot_features: int, context_features: int, path_features: int, hidden: int = 64):
        super().__init__()
        self.path_encoder = mlp([path_features, 32, 32])
        self.robot = mlp([robot_features + 32, hidden, hidden])
        self.context = mlp([context_features, hidden, hidden])
        self.value = mlp([2 * hidden, hidden, 1], nn.Tanh)

    def forward(self, inp: ModulatorInput) -> torch.Tensor:
        e = self.path_encoder(inp.paths)
        pm = inp.path_mask.unsqueeze(-1).to(e.dtype)
        r = self.robot(torch.cat((inp.robots, (e * pm).sum(2) / pm.sum(2).clamp(min=1.0)), -1))
        rm = inp.robot_mask.unsqueeze(-1).to(r.dtype)
        pooled = (r * rm).sum(1) / rm.sum(1).clamp(min=1.0)
        return self.value(torch.cat((pooled, self.context(inp.context)), -1)).squeeze(-1)


@dataclass
class Rollout:
    """Team steps collected with the current policy, padded to a common team size."""

    inputs: list[ModulatorInput] = field(default_factory=list)
    actions: list[torch.Tensor] = field(default_factory=list)
    log_probs: list[torch.Tensor] = field(default_factory=list)
    advantages: list[torch.Tensor] = field(default_factory=list)
    targets: list[torch.Tensor] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)
    episode_infos: list[dict] = field(default_factory=list)
    surplus: int = 0
    """Episodes :meth:`PPO.collect_vector` played past the kept prefix and dropped."""

    def add_episode(self, steps, rewards, values, dones, episode_return: float, info: dict, config) -> None:
        """Append one whole episode: ``steps`` ``(input, action, log_prob)``, its rewards and dones per step,
        ``values`` ``V(s^0..s^T)`` (the last 0 for a terminal state), with per-robot GAE (:func:`per_robot_gae`)."""
        N = steps[0][0].robots.shape[1]
        R = torch.stack(rewards).view(-1, N)
        mask = torch.stack([s[0].robot_mask[0] for s in steps])
        adv, targets = per_robot_gae(R, torch.stack(values), torch.tensor(dones), mask, config.gamma, config.lam)
        for t, (i, a, lp) in enumerate(steps):
            self.inputs.append(i)
            self.actions.append(a)
            self.log_probs.append(lp)
            self.advantages.append(adv[t])
            self.targets.append(targets[t])
        self.episode_returns.append(episode_return)
        self.episode_infos.append(info)


def _prefix(episodes: list[dict], frames: int) -> int | None:
    """The length of the shortest prefix of finished episodes with at least ``frames`` team steps (``None``
    while no such prefix is known)."""
    total = 0
    for k, e in enumerate(episodes):
        if e["final"] is None:
            return None
        total += len(e["steps"])
        if total >= frames:
            return k + 1
    return None


def _team(decision, j: int, robots: int):
    """Team ``j``'s decision in a padded batch, cut to its ``robots`` (what a single env's ``step`` reads)."""
    from wtfg.modulator import Decision

    if decision.kappa is not None:
        raise NotImplementedError("vectorised rollouts decide with the selector head; the admissible head's "
                                  "padded action cannot be cut to one team")

    def cut(x):
        return None if x is None else x[j:j + 1, :robots]

    return Decision(action=cut(decision.action), log_prob=cut(decision.log_prob), entropy=cut(decision.entropy),
                    selection=cut(decision.selection), gain=cut(decision.gain))


class PPO:
    """Collects team steps from a :class:`ModulatorEnv` and updates a policy and a central critic."""

    def __init__(self, policy: nn.Module, critic: nn.Module, config: PPOConfig | None = None):
        self.policy, self.critic, self.config = policy, critic, config or PPOConfig()
        self.policy_opt = torch.optim.Adam(policy.parameters(), lr=self.config.lr_policy)
        self.critic_opt = torch.optim.Adam(critic.parameters(), lr=self.config.lr_critic)
        self.updates = 0  # update() calls so far (the critic warm-up counts them)

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "critic": self.critic.state_dict(),
                "policy_opt": self.policy_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "updates": self.updates, "episode_length": getattr(self, "_episode_length", None)}

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state.get("updates", 0))
        if state.get("episode_length") is not None:  # collect_vector's schedule: a resumed run batches as before
            self._episode_length = float(state["episode_length"])
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.policy_opt.load_state_dict(state["policy_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])

    @torch.no_grad()
    def collect(self, env: ModulatorEnv, frames: int, seeds, generator: torch.Generator) -> Rollout:
        """Run whole episodes (seeds drawn from the iterator ``seeds``) until ``frames`` team steps.

        ``env``: one :class:`ModulatorEnv` (episodes one after the other, sampled from ``generator``), or a
        :class:`wtfg.rollouts.VectorModulatorEnv` (:meth:`collect_vector`).
        """
        if hasattr(env, "poll"):
            return self.collect_vector(env, frames, seeds, generator)
        out, cfg = Rollout(), self.config
        while len(out.actions) < frames:  # team steps, as the curve counts them
            inp = env.reset(next(seeds))
            steps, rewards, dones, values, ret = [], [], [], [], 0.0
            terminated = truncated = False
            while not (terminated or truncated):
                decision = self.policy(inp, generator=generator)
                values.append(self.critic(inp)[0])
                steps.append((inp, decision.action[0], decision.log_prob[0]))
                inp, reward, terminated, truncated, info = env.step(decision)
                rewards.append(torch.as_tensor(reward, dtype=torch.float32))
                dones.append(float(terminated))
                ret += float(torch.as_tensor(reward).sum())
            # a terminal state has no value; a cut-off one bootstraps from the critic
            values.append(torch.zeros(()) if terminated else self.critic(inp)[0])
            out.add_episode(steps, rewards, values, dones, ret, info, cfg)
        return out

    @torch.no_grad()
    def collect_vector(self, venv, frames: int, seeds, generator: torch.Generator) -> Rollout:
        """:meth:`collect` on the ``B`` envs of a :class:`wtfg.rollouts.VectorModulatorEnv`, one policy call per round.

        The rollout does not depend on ``B``: episode ``k`` plays the ``k``-th seed of ``seeds``, its
        decisions drawn from its own generator (seeded by the seed and one draw of ``generator`` per
        call; :func:`wtfg.modulator.team_uniforms`), and the rollout keeps the shortest prefix of
        episodes ``0, 1, …`` that reaches ``frames`` team steps. Which slot plays which episode,
        and when, changes only the wall time: a free slot starts the next episode unless the episodes
        begun are expected to fill the budget (those in flight counted at their length so far or the
        mean length of the episodes finished in this call or the last, whichever is larger); with
        none in flight and the budget short, it starts one. Episodes begun past the prefix (the
        ``surplus``, fewer than ``B``) are dropped, abandoned where they are once the prefix is complete
        (:meth:`~wtfg.rollouts.VectorModulatorEnv.abandon`), and their seeds are the next call's first. Same
        episodes as :meth:`collect` would play on those seeds, except for the sampling stream.
        """
        cfg = self.config
        salt = int(torch.randint(0, 2**62, (1,), generator=generator))
        episodes: list[dict] = []
        slot: dict[int, int] = {}  # slot → episode index
        idle: set[int] = set()

        def expected() -> float | None:  # the mean episode length, from this call's or the last call's episodes
            done = [len(e["steps"]) for e in episodes if e["final"] is not None]
            return sum(done) / len(done) if done else getattr(self, "_episode_length", None)

        def begin(b: int) -> None:
            mean = expected()
            begun = sum(len(e["steps"]) if e["final"] is not None or mean is None else max(len(e["steps"]), mean)
                        for e in episodes)
            played = sum(len(e["steps"]) for e in episodes)
            if played >= frames or (begun >= frames and slot):  # filled, or expected to be by those in flight
                idle.add(b)
                return
            idle.discard(b)
            s = int(next(seeds))
            g = torch.Generator().manual_seed((salt + s * 0x9E3779B97F4A7C15) % 2**63)
            episodes.append({"seed": s, "gen": g, "steps": [], "rewards": [], "dones": [], "values": [],
                             "return": 0.0, "info": {}, "final": None, "ended": None})
            slot[b] = len(episodes) - 1
            venv.start(b, s)

        for b in range(venv.batch):
            begin(b)
        while slot:
            ready = venv.poll()
            ended = [b for b in sorted(ready) if episodes[slot[b]]["ended"] is not None]
            if ended:  # the final observations: a cut-off episode bootstraps from the critic
                values = self.critic(pad_inputs([ready[b] for b in ended]))
                for j, b in enumerate(ended):
                    e = episodes[slot.pop(b)]
                    e["final"] = torch.zeros(()) if e["ended"] == "terminated" else values[j]
                if _prefix(episodes, frames) is not None:  # the kept episodes are all played: drop the rest
                    for b in slot:
                        venv.abandon(b)
                    break
                for b in sorted({*ended, *idle}):
                    begin(b)
            live = [b for b in sorted(ready) if b not in ended]
            if not live:
                continue
            batch = pad_inputs([ready[b] for b in live])
            decision = self.policy(batch, generator=[episodes[slot[b]]["gen"] for b in live])
            values = self.critic(batch)
            teams = {b: _team(decision, j, ready[b].robots.shape[1]) for j, b in enumerate(live)}
            acted = venv.act_all(teams)
            for j, b in enumerate(live):
                e, inp, team = episodes[slot[b]], ready[b], teams[b]
                e["values"].append(values[j])
                e["steps"].append((inp, team.action[0], team.log_prob[0]))
                reward, terminated, truncated, info = acted[b]
                e["rewards"].append(torch.as_tensor(reward, dtype=torch.float32))
                e["dones"].append(float(terminated))
                e["return"] += float(torch.as_tensor(reward).sum())
                if terminated or truncated:
                    e["ended"], e["info"] = ("terminated" if terminated else "truncated"), info
        keep = _prefix(episodes, frames)
        finished = [len(e["steps"]) for e in episodes if e["final"] is not None]
        self._episode_length = sum(finished) / len(finished)
        out = Rollout()
        for e in episodes[:keep]:
            out.add_episode(e["steps"], e["rewards"], [*e["values"], e["final"]], e["dones"], e["return"], e["info"],
                            cfg)
        out.surplus = len(episodes) - keep
        return out

    def update(self, rollout: Rollout, generator: torch.Generator) -> dict:
        """``epochs`` passes of minibatch PPO over the rollout; returns mean losses.

        During the first ``critic_warmup`` calls only the critic is fitted (the policy loss is still
        reported).
        """
        cfg = self.config
        fit_policy = self.updates >= cfg.critic_warmup
        batch = pad_inputs(rollout.inputs)
        B, N = batch.robot_mask.shape

        def pad_rows(rows):  # (N_k,) per team step → (B, N)
            out = torch.zeros(len(rows), N)
            for k, r in enumerate(rows):
                out[k, : r.shape[0]] = r
            return out

        actions = padded_actions(self.policy, rollout.actions, N, batch.paths.shape[2])
        old_lp = pad_rows(rollout.log_probs)
        adv_raw = pad_rows(rollout.advantages)
        targets = torch.stack(rollout.targets)
        stats = {"policy_loss": 0.0, "critic_loss": 0.0, "entropy": 0.0}
        n = 0
        for _ in range(cfg.epochs):
            order = torch.randperm(B, generator=generator)
            for start in range(0, B, cfg.minibatch):
                idx = order[start:start + cfg.minibatch]
                mb = batch.index(idx)
                acting = mb.acting
                adv = normalize_advantages(adv_raw[idx], acting)
                d = self.policy(mb, action=actions[idx])
                policy_loss = clipped_surrogate(d.log_prob, old_lp[idx], adv, acting, cfg.clip)
                entropy = (d.entropy * acting).sum(1).mean()
                critic_loss = ((self.critic(mb) - targets[idx]) ** 2).mean()
                loss = policy_loss - cfg.entropy_coef * entropy + cfg.critic_coef * critic_loss
                self.policy_opt.zero_grad()
                self.critic_opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
                nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                if fit_policy:
                    self.policy_opt.step()
                self.critic_opt.step()
                stats["policy_loss"] += policy_loss.item()
                stats["critic_loss"] += critic_loss.item()
                stats["entropy"] += entropy.item()
                n += 1
        self.updates += 1
        return {k: v / max(n, 1) for k, v in stats.items()}
