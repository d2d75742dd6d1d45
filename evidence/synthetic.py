"""A data-generating process with a known world/task structure, for validating the theory.

**World** (fixed, known analytically — the AICON graph's part): a planar robot at ``x ∈ [-1, 1]²``
with heading ``ψ`` moves by ``R(ψ) D a`` for a body-frame action ``a ∈ R²``, ``D = diag(1, anisotropy)``.
Each of ``P`` goals ``g_p`` has the cost ``½‖x + R(ψ) D a - g_p‖²``; its gradient path at ``a = 0``
is ``∇^p_a = D R(ψ)ᵀ (x - g_p)``. A path is unavailable with probability ``dropout`` (one stays
available in every row).

**Task** (varies across episodes, what a demonstrator's θ_task encodes): a context ``y ~ N(0, I_C)``
sets ``z = W [y; 1]``; the demonstrator follows the admissible law (eq. ``admissible``)
``a = -Ξ(y) Σ_p κ_p(y) ∇^p + σ ε`` with ``κ = softmax(z_κ)``, ``Ξ = Exp(sym z_Ξ)`` (continuous form),
or picks a path ``c ~ softmax(z_κ)`` (selector form).

So the true class is :class:`~wtfg.evidence.classes.WorldTask` with ``inputs="context"`` and no
hidden layer, and ``W`` (:meth:`SyntheticWorldTask.true_parameters`) is its true ``θ_task``. The raw
observations an end-to-end class reads are ``[x, cos ψ, sin ψ, g_1 … g_P, y]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from wtfg.evidence.classes import WorldTask
from wtfg.evidence.dataset import PolicyDataset

from wtfg.config import option
from wtfg.rules import modulated_step, simplex, spd


@dataclass
class SyntheticConfig:
    """The synthetic world/task process."""

    n_paths: int = option(3, "gradient paths (goals) per step")
    context_dim: int = option(2, "dimension of the task context y")
    noise: float = option(0.1, "the demonstrator's action noise σ")
    anisotropy: float = option(0.5, "motion of the robot's second body axis per unit action (the world's kinematics)")
    task_scale: float = option(2.0, "scale of the true modulator's weights on the context")
    xi_scale: float = option(0.3, "scale of the true preconditioner's log-entries")
    dropout: float = option(0.1, "probability that a gradient path is unavailable in a row")
    seed: int = option(0, "seed of the true task parameters")

    def __post_init__(self):
        if self.n_paths < 2 or self.context_dim < 1:
            raise ValueError(f"need n_paths >= 2 and context_dim >= 1, got {self.n_paths}, {self.context_dim}")
        if self.noise <= 0 or self.anisotropy <= 0 or not 0 <= self.dropout < 1:
            raise ValueError("noise and anisotropy must be positive and dropout in [0, 1)")


FORMS = ("continuous", "selector")


class SyntheticWorldTask:
    """Samples :class:`~wtfg.evidence.dataset.PolicyDataset`\\ s from the process of the module docstring.

    >>> process = SyntheticWorldTask(SyntheticConfig(seed=1))
    >>> data = process.sample(5, seed=0)
    >>> tuple(data.gradients.shape), tuple(data.actions.shape), tuple(data.raw.shape)
    ((5, 3, 2), (5, 2), (5, 12))
    """

    action_dim = 2

    def __init__(self, config: SyntheticConfig | None = None):
        self.config = config or SyntheticConfig()
        c = self.config
        g = torch.Generator().manual_seed(c.seed)
        n_xi = self.action_dim * (self.action_dim + 1) // 2
        w_kappa = c.task_scale * torch.randn(c.n_paths, c.context_dim + 1, generator=g, dtype=torch.float64)
        w_kappa[:, -1] *= 0.25
        w_xi = c.xi_scale * torch.randn(n_xi, c.context_dim + 1, generator=g, dtype=torch.float64)
        self.weights = torch.cat([w_kappa, w_xi])  # (P + 3, C + 1): z = W [y; 1]

    def true_class(self, form: str = "continuous") -> WorldTask:
        """The class that contains the process: the world/task factorisation with an affine modulator."""
        return WorldTask(form, inputs="context", name="world/task")

    def true_parameters(self, form: str = "continuous") -> torch.Tensor:
        """``θ_task`` of :meth:`true_class` (flat, in its layout)."""
        w = self.weights if form == "continuous" else self.weights[: self.config.n_paths]
        return w.reshape(-1).clone()

    def world_gradients(self, position: torch.Tensor, heading: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """``∇^p_a = D R(ψ)ᵀ (x - g_p)`` ``(N, P, 2)``.

        Args: ``position`` ``(N, 2)``, ``heading`` ``(N,)``, ``goals`` ``(N, P, 2)``.
        """
        c, s = torch.cos(heading), torch.sin(heading)
        rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (N, 2, 2) body → world
        diff = position.unsqueeze(1) - goals
        body = torch.einsum("nji,npj->npi", rot, diff)  # R^T (x - g)
        return body * torch.tensor([1.0, self.config.anisotropy], dtype=torch.float64)

    def sample(self, n: int, seed: int = 0, form: str = "continuous") -> PolicyDataset:
        """``n`` decisions of the demonstrator (same ``seed``, same data)."""
        if form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}, got {form!r}")
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        c = self.config
        g = torch.Generator().manual_seed(10_000 + seed)
        f64 = torch.float64
        position = 2 * torch.rand(n, 2, generator=g, dtype=f64) - 1
        heading = (2 * torch.rand(n, generator=g, dtype=f64) - 1) * math.pi
        goals = 2 * torch.rand(n, c.n_paths, 2, generator=g, dtype=f64) - 1
        context = torch.randn(n, c.context_dim, generator=g, dtype=f64)
        available = torch.rand(n, c.n_paths, generator=g, dtype=f64) >= c.dropout
        keep = torch.randint(0, c.n_paths, (n,), generator=g)
        available[torch.arange(n), keep] = True
        gradients = self.world_gradients(position, heading, goals)
        z = torch.cat([context, torch.ones(n, 1, dtype=f64)], 1) @ self.weights.T
        p = c.n_paths
        raw = torch.cat([position, torch.cos(heading)[:, None], torch.sin(heading)[:, None], goals.reshape(n, -1),
                         context], 1)
        if form == "selector":
            probs = simplex(z[:, :p], available)
            choices = torch.multinomial(probs, 1, generator=g).squeeze(1)
            return PolicyDataset(context=context, choices=choices, gradients=gradients, available=available, raw=raw)
        a = self.action_dim
        iu = torch.triu_indices(a, a)
        sym = torch.zeros(n, a, a, dtype=f64)
        sym[:, iu[0], iu[1]] = z[:, p:]
        sym[:, iu[1], iu[0]] = z[:, p:]
        step = modulated_step(gradients, simplex(z[:, :p], available), spd(sym))
        actions = -step + c.noise * torch.randn(n, a, generator=g, dtype=f64)
        return PolicyDataset(context=context, actions=actions, gradients=gradients, available=available, raw=raw)
