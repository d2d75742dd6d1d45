"""The task factor: small policies that choose and scale the gradient paths of an AICON graph.

* :class:`PathModulator` — the 2-D tasks' modulator (paper appendix B.1): per-robot features,
  a robot branch, a context branch, fusion, one self-attention layer over the robots with a
  key-padding mask for inactive slots, and a head. Every path is scored by the same network from
  the robot's embedding and that path's features, so the model is permutation-invariant over
  robots *and* paths and one model serves any team size and number of targets. (The paper's
  selector is an MLP with one output per target; scoring each path with shared weights is the
  count-invariant form of it.)
* Heads: :class:`SelectorGainHead` — a categorical choice of one path (sampled when training,
  greedy when evaluating; the paper's ``OneHotCategorical``, here with indices) and a gain
  ``κ_r = κ_base + Δκ_r`` with ``Δκ_r ~ N(loc, softplus(raw)²)``; :class:`AdmissibleHead` — the
  general law of eq. ``policy``: ``κ = softmax(z_κ)`` over the paths and ``Ξ = Exp(sym z_Ξ)``,
  with Gaussian exploration on ``(z_κ, z_Ξ)`` when it is trained by reinforcement.
* The handover's LD selector of appendix B.2: :class:`ArmSelector` (per-arm MLP of width 32,
  masked softmax, shared by both arms). Its RL selector is a Stable-Baselines3 policy defined in
  the handover's task package (``SelectorNet``, trained by ``MaskablePPO``).

Batched inputs are :class:`ModulatorInput`; every mask is ``True`` where a slot is real/valid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.distributions import Categorical, Normal

from wtfg.rules import simplex, spd

NEG = -1e9  # logit of an invalid choice: finite, so rows with nothing valid stay NaN-free


def mlp(sizes: list[int], activation=nn.ReLU) -> nn.Sequential:
    """Linear layers of ``sizes`` with ``activation`` between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


def robot_ids(n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """The normalised identifiers ``(2r + 1) / 2n`` of ``n`` robots, randomly permuted (one episode's)."""
    ids = (2 * torch.arange(n, dtype=torch.float32) + 1) / (2 * n)
    return ids[torch.randperm(n, generator=generator)]


@dataclass
class ModulatorInput:
    """One batch of per-robot observations.

    Attributes:
        robots: ``(B, N, F_r)`` per-robot features (identifier, proprioception, teammates).
        context: ``(B, C)`` shared task context.
        paths: ``(B, N, P, F_p)`` per-robot features of each gradient path (e.g. the first two
            components of ``∇^p_a g``).
        robot_mask: ``(B, N)`` active robot slots.
        path_mask: ``(B, N, P)`` available paths.
    """

    robots: torch.Tensor
    context: torch.Tensor
    paths: torch.Tensor
    robot_mask: torch.Tensor
    path_mask: torch.Tensor

    def __post_init__(self):
        B, N = self.robots.shape[:2]
        P = self.paths.shape[2]
        shapes = {"context": (self.context.shape[0],), "paths": self.paths.shape[:2],
                  "robot_mask": self.robot_mask.shape, "path_mask": self.path_mask.shape}
        want = {"context": (B,), "paths": (B, N), "robot_mask": (B, N), "path_mask": (B, N, P)}
        for k, v in shapes.items():
            if tuple(v) != want[k]:
                raise ValueError(f"ModulatorInput: {k} has shape {tuple(v)}, expected {want[k]} "
                                 f"(robots is {tuple(self.robots.shape)}, paths {tuple(self.paths.shape)})")
        if self.robot_mask.dtype != torch.bool or self.path_mask.dtype != torch.bool:
            raise ValueError("ModulatorInput: robot_mask and path_mask must be bool tensors")
        if not bool(self.robot_mask.any(dim=1).all()):
            raise ValueError("ModulatorInput: every batch row needs at least one active robot")
        for k in ("robots", "context", "paths"):
            if not bool(torch.isfinite(getattr(self, k)).all()):
                raise ValueError(f"ModulatorInput: {k} contains NaN or inf")

    @property
    def acting(self) -> torch.Tensor:
        """``(B, N)`` robots that are active and have at least one available path."""
        return self.robot_mask & self.path_mask.any(dim=2)

    def index(self, i) -> ModulatorInput:
        """The rows ``i`` of the batch."""
        return ModulatorInput(self.robots[i], self.context[i], self.paths[i], self.robot_mask[i], self.path_mask[i])

    def team(self, j: int, paths: int | None = None) -> ModulatorInput:
        """Team ``j`` alone, with its first ``paths`` paths (default all): a slice of this batch, whose checks
        it passed (the shapes, masks and finiteness hold for every row), so not checked again."""
        p = slice(None, paths)
        out = object.__new__(ModulatorInput)
        out.__dict__.update(robots=self.robots[j:j + 1], context=self.context[j:j + 1],
                            paths=self.paths[j:j + 1, :, p], robot_mask=self.robot_mask[j:j + 1],
                            path_mask=self.path_mask[j:j + 1, :, p])
        return out


@dataclass
class Decision:
    """What a modulator head decided, per robot.

    Attributes:
        action: ``(B, N, A)`` the sampled raw action (selector: index and ``Δκ``; admissible: ``z``).
        log_prob: ``(B, N)`` its log-probability (0 where the robot does not act).
        entropy: ``(B, N)``.
        selection: ``(B, N)`` chosen path (selector head; ``-1`` where the robot does not act).
        gain: ``(B, N)`` ``κ_r`` (selector head).
        kappa: ``(B, N, P)`` path weights (admissible head).
        xi: ``(B, N, d, d)`` preconditioner (admissible head).
    """

    action: torch.Tensor
    log_prob: torch.Tensor
    entropy: torch.Tensor
    selection: torch.Tensor | None = None
    gain: torch.Tensor | None = None
    kappa: torch.Tensor | None = None
    xi: torch.Tensor | None = None


class SelectorGainHead(nn.Module):
    """Path selector (categorical over the available paths) and gain ``κ_base + Δκ``.

    ``action[..., 0]`` is the path index (as a float), ``action[..., 1]`` the gain offset ``Δκ``.
    With ``steepest_prior=β0`` each path's logit also gets ``β log ‖∇^p‖`` (``β`` learned, from
    ``β0``; the path's first two features are its gradient): the untrained selector is then
    AICON's steepest path, sharpened by ``β``, and learning moves it only where that pays.
    """

    def __init__(self, hidden: int, path_embedding: int, *, kappa_base: float = 100.0, gain: bool = True,
                 steepest_prior: float | None = None):
        super().__init__()
        self.kappa_base, self.has_gain = float(kappa_base), gain
        self.score = mlp([hidden + path_embedding, 64, 1], nn.Tanh)
        self.gain = mlp([hidden, 64, 2], nn.Tanh)
        if steepest_prior is not None:
            if not steepest_prior > 0:
                raise ValueError(f"SelectorGainHead: steepest_prior must be positive, got {steepest_prior}")
            self.log_beta = nn.Parameter(torch.tensor(math.log(steepest_prior)))

    def steepness(self, paths: torch.Tensor) -> torch.Tensor:
        """``β log ‖∇^p‖`` per path from its first two features (the gradient), or 0 without the prior."""
        if not hasattr(self, "log_beta"):
            return torch.zeros(paths.shape[:-1], dtype=paths.dtype)
        return self.log_beta.exp() * paths[..., :2].norm(dim=-1).clamp(min=1e-6).log()

    def logits(self, h, e, path_mask, paths) -> torch.Tensor:
        """``(B, N, P)`` unnormalised path logits per robot (:data:`NEG` where a path is unavailable)."""
        P = e.shape[2]
        joint = torch.cat((h.unsqueeze(2).expand(-1, -1, P, -1), e), dim=-1)
        return (self.score(joint).squeeze(-1) + self.steepness(paths)).masked_fill(~path_mask, NEG)

    def distributions(self, h, e, path_mask, paths):
        """``Categorical`` over paths and ``Normal`` over ``Δκ`` per robot."""
        loc, raw = self.gain(h).unbind(-1)
        return Categorical(logits=self.logits(h, e, path_mask, paths)), Normal(loc, nn.functional.softplus(raw) + 1e-4)

    def decide(self, h, e, inp: ModulatorInput, *, greedy: bool, generator=None, action=None) -> Decision:
        select, gain = self.distributions(h, e, inp.path_mask, inp.paths)
        if action is None:
            if greedy:
                index, delta = select.probs.argmax(-1), gain.mean
            elif isinstance(generator, (list, tuple)):  # one generator per team (rollouts independent of the batch)
                u = team_uniforms(generator, inp.robot_mask, 3)
                index = inverse_cdf(select.probs, u[..., 0])
                delta = gain.mean + gain.stddev * box_muller(u[..., 1], u[..., 2]).to(gain.mean.dtype)
            else:
                probs = select.probs
                index = torch.multinomial(probs.flatten(0, 1), 1, generator=generator).view(probs.shape[:2])
                delta = gain.mean + gain.stddev * torch.randn(gain.mean.shape, generator=generator)
            action = torch.stack((index.to(delta.dtype), delta), dim=-1)
        index, delta = action[..., 0].long(), action[..., 1]
        acting = inp.acting
        log_prob = select.log_prob(index.clamp(min=0))
        entropy = select.entropy()
        if self.has_gain:
            log_prob, entropy = log_prob + gain.log_prob(delta), entropy + gain.entropy()
        zero = torch.zeros_like(log_prob)
        return Decision(action=action, log_prob=torch.where(acting, log_prob, zero),
                        entropy=torch.where(acting, entropy, zero), selection=torch.where(acting, index, -1),
                        gain=self.kappa_base + (delta if self.has_gain else torch.zeros_like(delta)))


class AdmissibleHead(nn.Module):
    """The general task-factor law: ``κ = softmax(z_κ)`` over the available paths, ``Ξ = Exp(sym z_Ξ)``.

    For reinforcement learning the raw outputs ``z = (z_κ, vec z_Ξ)`` are the action, explored
    with a learned state-independent Gaussian; ``greedy`` returns the mean. The action is padded
    to ``P_max + d²`` per robot: path scores first, then the ``d × d`` matrix.
    """

    def __init__(self, hidden: int, path_embedding: int, action_dim: int, *, init_std: float = 0.3):
        super().__init__()
        self.d = int(action_dim)
        self.score = mlp([hidden + path_embedding, 64, 1], nn.Tanh)
        self.matrix = mlp([hidden, 64, self.d * self.d], nn.Tanh)
        self.log_std = nn.Parameter(torch.full((2,), math.log(init_std)))  # (paths, matrix)

    def pad_actions(self, actions: list[torch.Tensor], robots: int, paths: int) -> torch.Tensor:
        """Team steps' actions ``(N_k, P_k + d²)`` → ``(B, robots, paths + d²)`` in the padded batch's layout:
        each step's path scores in the first ``P_k`` columns, its matrix in the last ``d²``."""
        dd = self.d * self.d
        out = torch.zeros(len(actions), robots, paths + dd)
        for k, a in enumerate(actions):
            p = a.shape[1] - dd
            out[k, : a.shape[0], :p] = a[:, :p]
            out[k, : a.shape[0], paths:] = a[:, p:]
        return out

    def decide(self, h, e, inp: ModulatorInput, *, greedy: bool, generator=None, action=None) -> Decision:
        P = e.shape[2]
        joint = torch.cat((h.unsqueeze(2).expand(-1, -1, P, -1), e), dim=-1)
        mean = torch.cat((self.score(joint).squeeze(-1), self.matrix(h)), dim=-1)
        std = torch.cat((self.log_std[0].exp().expand(P), self.log_std[1].exp().expand(self.d * self.d)))
        dist = Normal(mean, std)
        if action is None:
            if greedy:
                action = mean
            elif isinstance(generator, (list, tuple)):
                raise NotImplementedError("one generator per team samples the selector head; the admissible head's "
                                          "action is padded to the batch's path count, so draw it with one generator")
            else:
                action = mean + std * torch.randn(mean.shape, generator=generator)
        valid = torch.cat((inp.path_mask, torch.ones(*inp.path_mask.shape[:2], self.d * self.d, dtype=torch.bool)), -1)
        log_prob = (dist.log_prob(action) * valid).sum(-1)
        entropy = (dist.entropy() * valid).sum(-1)
        acting = inp.acting
        zero = torch.zeros_like(log_prob)
        kappa = simplex(action[..., :P], inp.path_mask)
        xi = spd(action[..., P:].reshape(*action.shape[:2], self.d, self.d))
        return Decision(action=action, log_prob=torch.where(acting, log_prob, zero),
                        entropy=torch.where(acting, entropy, zero), kappa=kappa, xi=xi)


class PathModulator(nn.Module):
    """The 2-D tasks' modulator (appendix B.1), permutation-invariant over robots and paths.

    Args:
        robot_features: ``F_r``; context_features: ``C``; path_features: ``F_p``.
        head: ``"selector"`` (path choice + gain, the paper's) or ``"admissible"`` (κ, Ξ).
        action_dim: the action's dimension (admissible head only).
        kappa_base: the task's base gain (selector head).
        gain: learn the gain offset (``False``: the gain is ``kappa_base``).
        steepest_prior: ``β0`` of :class:`SelectorGainHead`'s steepest-path prior (``None``: the
            paper's selector, without it).
    """

    def __init__(self, robot_features: int, context_features: int, path_features: int, *,
                 head: str = "selector", action_dim: int = 2, kappa_base: float = 100.0, gain: bool = True,
                 hidden: int = 128, path_embedding: int = 32, steepest_prior: float | None = None):
        super().__init__()
        self.path_encoder = mlp([path_features, path_embedding, path_embedding])
        self.robot_branch = mlp([robot_features + path_embedding, 64, 64])
        self.context_branch = mlp([context_features, 128, 64])
        self.fusion = nn.Linear(128, hidden)
        self.attention = nn.TransformerEncoderLayer(hidden, nhead=4, dim_feedforward=256, dropout=0.0,
                                                    batch_first=True)
        if head == "selector":
            self.head = SelectorGainHead(hidden, path_embedding, kappa_base=kappa_base, gain=gain,
                                         steepest_prior=steepest_prior)
        elif head == "admissible":
            if steepest_prior is not None:
                raise ValueError("PathModulator: steepest_prior belongs to the selector head, not 'admissible'")
            self.head = AdmissibleHead(hidden, path_embedding, action_dim)
        else:
            raise ValueError(f"PathModulator: head must be 'selector' or 'admissible', got {head!r}")

    def embed(self, inp: ModulatorInput) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-robot embeddings ``(B, N, H)`` after attention, and path embeddings ``(B, N, P, E)``."""
        e = self.path_encoder(inp.paths)
        m = inp.path_mask.unsqueeze(-1).to(e.dtype)
        pooled = (e * m).sum(2) / m.sum(2).clamp(min=1.0)
        r = self.robot_branch(torch.cat((inp.robots, pooled), dim=-1))
        c = self.context_branch(inp.context).unsqueeze(1).expand(-1, r.shape[1], -1)
        h = self.fusion(torch.cat((r, c), dim=-1))
        h = self.attention(h, src_key_padding_mask=~inp.robot_mask)
        return h, e

    def path_logits(self, inp: ModulatorInput) -> torch.Tensor:
        """``(B, N, P)`` the selector head's unnormalised path logits (the choice's likelihood; the gain aside)."""
        if not isinstance(self.head, SelectorGainHead):
            raise TypeError("PathModulator.path_logits: only the selector head chooses paths")
        h, e = self.embed(inp)
        return self.head.logits(h, e, inp.path_mask, inp.paths)

    def forward(self, inp: ModulatorInput, *, greedy: bool = False, generator=None,
                action: torch.Tensor | None = None) -> Decision:
        """Decide per robot; with ``action`` given, evaluate its log-probability instead (PPO).

        ``generator``: a ``torch.Generator`` for the sampling, or a list of one per team (row ``b`` drawn
        from ``generator[b]`` alone, so a team's draw does not depend on the others in the batch).
        """
        h, e = self.embed(inp)
        return self.head.decide(h, e, inp, greedy=greedy, generator=generator, action=action)


def team_uniforms(generators, robot_mask: torch.Tensor, k: int) -> torch.Tensor:
    """``(B, N, k)`` float64 uniforms in ``[0, 1)``: team ``b``'s from ``generators[b]`` alone, robot after robot.

    Each call draws ``k`` values per robot of the team's own (unpadded: up to its last robot in
    ``robot_mask``) size, and ``torch.rand`` of float64 is a prefix-stable stream, so a robot's draws
    depend neither on the other teams nor on how many robots or paths the batch is padded to
    (``torch.multinomial`` and ``torch.randn`` are not prefix-stable); padded robots get 0.5.
    """
    B, N = robot_mask.shape[:2]
    if len(generators) != B:
        raise ValueError(f"one generator per team: got {len(generators)} generators for a batch of {B} teams")
    out = torch.full((B, N, k), 0.5, dtype=torch.float64)
    for b, g in enumerate(generators):
        real = robot_mask[b].nonzero()
        n = int(real.max()) + 1 if len(real) else 0
        out[b, :n] = torch.rand(n * k, generator=g, dtype=torch.float64).view(n, k)
    return out


def inverse_cdf(probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The category of each row of ``probs`` (``(..., P)``) at the uniform ``u`` (``(...)``); zero-probability
    categories (masked or padded paths) are never drawn."""
    cdf = probs.double().cumsum(-1)
    index = torch.searchsorted(cdf, (u * cdf[..., -1]).unsqueeze(-1), right=True).squeeze(-1)
    return index.clamp(max=probs.shape[-1] - 1)


def box_muller(u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
    """Standard normals from two uniforms in ``[0, 1)``."""
    return torch.sqrt(-2.0 * torch.log1p(-u1)) * torch.cos(2.0 * math.pi * u2)


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``logits`` with invalid candidates set to a large negative number."""
    if mask.shape != logits.shape:
        raise ValueError(f"mask shape {tuple(mask.shape)} does not match logits {tuple(logits.shape)}")
    return logits.masked_fill(~mask, NEG)


class ArmSelector(nn.Module):
    """Handover LD selector: scores one arm's candidates, masked softmax; shared by both arms."""

    def __init__(self, arm_features: int, *, candidates: int = 7, width: int = 32):
        super().__init__()
        self.net = mlp([arm_features, width, width, candidates], nn.ReLU)

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``features (..., F)``, ``mask (..., K)`` → log-probabilities ``(..., K)`` (invalid ≈ -inf)."""
        return torch.log_softmax(masked_logits(self.net(features), mask), dim=-1)


class CandidateScorer(nn.Module):
    """A supervised selector over any number of candidates: one shared MLP scores ``[context, candidate]``.

    ``context (B, C)``, ``candidates (B, K, F)``, ``mask (B, K)`` → log-probabilities ``(B, K)``.
    """

    def __init__(self, context_features: int, candidate_features: int, *, width: int = 64):
        super().__init__()
        self.net = mlp([context_features + candidate_features, width, width, 1], nn.ReLU)

    def forward(self, context: torch.Tensor, candidates: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        K = candidates.shape[1]
        joint = torch.cat((context.unsqueeze(1).expand(-1, K, -1), candidates), dim=-1)
        return torch.log_softmax(masked_logits(self.net(joint).squeeze(-1), mask), dim=-1)


def soft_label_cross_entropy(log_probs: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None):
    """``−Σ_k y_k log p_k`` averaged over samples (optionally weighted), for soft labels ``y`` on the simplex."""
    if labels.shape != log_probs.shape:
        raise ValueError(f"labels {tuple(labels.shape)} and log_probs {tuple(log_probs.shape)} differ")
    loss = -(labels * log_probs.clamp(min=NEG)).sum(-1)
    if weights is None:
        return loss.mean()
    return (weights * loss).sum() / weights.sum()
