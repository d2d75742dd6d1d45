"""Policy classes as likelihoods of a dataset of (context, action) pairs (paper section 3).

Each class maps a flat parameter vector ``θ`` (see :mod:`wtfg.evidence.parameters`) to per-row
outputs — action means for the Gaussian (``continuous``) form, path logits for the categorical
(``selector``) form — and so defines ``P(D | θ, M)``:

* :class:`StructureOnly` — AICON's rule (eq. ``aicon_og``) with its few free parameters: per-axis
  gains ``w`` (``a = -w ⊙ ∇^{p*}``), or for choices a sharpness ``β`` (``logits = β‖∇^p‖``, the
  steepest path as ``β → ∞``).
* :class:`WorldTask` — the AICON gradient features modulated by a learned ``θ_task``: the
  admissible law (eq. ``admissible``/``policy``) ``a = -Ξ(y) Σ_p κ_p(y) ∇^p`` with ``κ = softmax(z_κ)``
  and ``Ξ = Exp(sym z_Ξ)``, or the discrete selector form (appendix B) ``logits = z(y)``. ``inputs``
  picks what the modulator reads: the task context (the world/task factorisation), the raw
  observations (a mismatched factorisation that lets the task factor depend on the world state), or
  nothing (a constant modulator: an independence the data may not have).
* :class:`EndToEnd` — one network from the raw observations to the action mean or the logits.
* :class:`LinearContext` — actions (or logits) affine in the context: Bayesian linear (logistic)
  regression, the case where the Laplace approximation is exact (the reference for the tests).

The Gaussian noise scale ``σ`` is not in ``θ``: like the prior precisions it is a hyperparameter
optimised by evidence (:mod:`wtfg.evidence.laplace`), for every class alike.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch
from wtfg.evidence.dataset import DatasetError, PolicyDataset
from wtfg.evidence.likelihoods import CATEGORICAL, GAUSSIAN, mask_logits
from wtfg.evidence.parameters import MLP, Block, Layout

from wtfg.rules import modulated_step, simplex, spd

FORMS = {"continuous": GAUSSIAN, "selector": CATEGORICAL}


def _likelihood_of(form: str) -> str:
    if form not in FORMS:
        raise ValueError(f"form must be one of {sorted(FORMS)}, got {form!r}")
    return FORMS[form]


def _need(data: PolicyDataset, name: str, who: str) -> torch.Tensor:
    value = getattr(data, name)
    if value is None:
        raise DatasetError(f"{who} reads {name}, which this dataset does not have")
    return value


class PolicyClass(ABC):
    """A model class ``M``: a likelihood ``P(D | θ, M)`` of a flat ``θ``, Gaussian prior around :meth:`prior_mean`.

    Subclasses set ``name`` and ``likelihood`` (``"gaussian"`` or ``"categorical"``) and give
    :meth:`layout` and :meth:`outputs`.
    """

    name: str
    likelihood: str

    @abstractmethod
    def layout(self, data: PolicyDataset) -> Layout:
        """The parameter blocks for data of this shape (raises :class:`DatasetError` if a needed tensor is missing)."""

    @abstractmethod
    def outputs(self, params: dict[str, torch.Tensor], data: PolicyDataset, record: list | None = None) -> torch.Tensor:
        """``(N, K)`` action means or logits; ``params`` is ``layout.unflatten(θ)``, ``record`` goes to the MLPs."""

    def prior_mean(self, layout: Layout) -> torch.Tensor:
        """``θ₀`` ``(d,)``, the centre of the prior (zeros unless the class has a natural default)."""
        return torch.zeros(layout.dim, dtype=torch.float64)

    def initial(self, layout: Layout, generator: torch.Generator) -> torch.Tensor:
        """Where the MAP fit starts: the prior mean plus small noise (breaks the symmetry of networks)."""
        return self.prior_mean(layout) + 0.1 * torch.randn(layout.dim, generator=generator, dtype=torch.float64)

    def predict(self, theta: torch.Tensor, data: PolicyDataset, record: list | None = None) -> torch.Tensor:
        """``(N, K)`` outputs at the flat ``theta``."""
        return self.outputs(self.layout(data).unflatten(theta), data, record)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}>"


def _steepest_index(data: PolicyDataset) -> torch.Tensor:
    """``(N,)`` index of the available path with the largest gradient norm (eq. ``aicon_og``)."""
    norms = data.gradients.norm(dim=-1).masked_fill(~data.available, -1.0)
    return norms.argmax(dim=1)


class StructureOnly(PolicyClass):
    """AICON's steepest-path rule with its few free parameters (no learned task component).

    Continuous: ``a = -w ⊙ ∇^{p*}``, ``θ = w`` ``(A,)`` (prior around ``w = 1``, AICON's default gain).
    Selector: ``logits_p = β ‖∇^p‖``, ``θ = β`` ``(1,)``.
    """

    def __init__(self, form: str = "continuous", name: str = "structure-only"):
        self.form = form
        self.likelihood = _likelihood_of(form)
        self.name = name

    def layout(self, data):
        g = _need(data, "gradients", self.name)
        if self.form == "continuous":
            return Layout([Block("gain", (g.shape[2],), "rule")])
        return Layout([Block("sharpness", (1,), "rule")])

    def prior_mean(self, layout):
        return torch.ones(layout.dim, dtype=torch.float64) if self.form == "continuous" \
            else torch.zeros(layout.dim, dtype=torch.float64)

    def outputs(self, params, data, record=None):
        g = data.gradients
        if self.form == "continuous":
            best = g[torch.arange(len(data)), _steepest_index(data)]
            any_available = data.available.any(dim=1, keepdim=True)
            return -params["gain"] * best * any_available
        return mask_logits(params["sharpness"] * g.norm(dim=-1), data.available)


def symmetric_exp(s: torch.Tensor) -> torch.Tensor:
    """``Exp(S)`` of symmetric ``(..., a, a)`` matrices: :func:`wtfg.rules.spd`, in closed form for ``a = 2``.

    For ``S = m I + [[d, b], [b, -d]]``, ``δ² = d² + b²``: ``Exp(S) = e^m (cosh δ I + sinh δ / δ (S - m I))``
    (15× faster than ``matrix_exp`` with its backward here; series near ``δ = 0`` keep the second
    derivatives finite; a test holds it equal to :func:`wtfg.rules.spd` with its Hessian).
    """
    if s.shape[-1] != 2:
        return spd(s)
    a, b, c = s[..., 0, 0], 0.5 * (s[..., 0, 1] + s[..., 1, 0]), s[..., 1, 1]
    m, d = 0.5 * (a + c), 0.5 * (a - c)
    q = d * d + b * b
    small = q < 1e-6
    root = torch.sqrt(torch.where(small, torch.ones_like(q), q))
    ch = torch.where(small, 1 + q / 2 + q * q / 24, torch.cosh(root))
    sh = torch.where(small, 1 + q / 6 + q * q / 120, torch.sinh(root) / root)
    e = torch.exp(m)
    off = e * sh * b
    return torch.stack([torch.stack([e * (ch + sh * d), off], -1), torch.stack([off, e * (ch - sh * d)], -1)], -2)


def _symmetric_basis(a: int) -> torch.Tensor:
    """``(a(a+1)/2, a·a)``: maps the upper-triangle entries of a symmetric matrix to its flattened form."""
    iu = torch.triu_indices(a, a)
    basis = torch.zeros(iu.shape[1], a * a, dtype=torch.float64)
    for k, (i, j) in enumerate(iu.T.tolist()):
        basis[k, i * a + j] = 1.0
        basis[k, j * a + i] = 1.0
    return basis


class WorldTask(PolicyClass):
    """The world/task class: the AICON gradient paths modulated by a small learned ``θ_task``.

    Args:
        form: ``"continuous"`` (eq. ``admissible``: ``a = -Ξ Σ κ_p ∇^p``) or ``"selector"`` (logits over paths).
        inputs: what the modulator reads: ``"context"`` (the task context ``y``), ``"raw"`` (the raw
            observations, a mismatched factorisation), ``"none"`` (constant ``κ``, ``Ξ``).
        hidden: hidden widths of the modulator network (``()``: affine in the inputs).
        modulate_xi: also learn ``Ξ`` (continuous form); ``False`` keeps ``Ξ = I``.
        name: the row label in reports (default ``"world/task[inputs]"``).
    """

    INPUTS = ("context", "raw", "none")

    def __init__(self, form: str = "continuous", inputs: str = "context", hidden: Sequence[int] = (),
                 modulate_xi: bool = True, activation: str = "tanh", name: str | None = None):
        if inputs not in self.INPUTS:
            raise ValueError(f"inputs must be one of {self.INPUTS}, got {inputs!r}")
        self.form = form
        self.likelihood = _likelihood_of(form)
        self.inputs = inputs
        self.hidden = tuple(hidden)
        self.modulate_xi = modulate_xi and form == "continuous"
        self.activation = activation
        self.name = name or f"world/task[{inputs}]"

    def _sizes(self, data) -> tuple[int, int, int]:
        g = _need(data, "gradients", self.name)
        p, a = g.shape[1], g.shape[2]
        k = p + (a * (a + 1) // 2 if self.modulate_xi else 0)
        n_in = 0 if self.inputs == "none" else _need(data, self.inputs, self.name).shape[1]
        return n_in, k, a

    def _network(self, data) -> MLP | None:
        n_in, k, _ = self._sizes(data)
        return None if n_in == 0 else MLP("task", (n_in, *self.hidden, k), "task", self.activation)

    def layout(self, data):
        net = self._network(data)
        if net is None:
            return Layout([Block("task.bias", (self._sizes(data)[1],), "task")])
        return Layout(net.blocks())

    def outputs(self, params, data, record=None):
        p = data.n_paths
        net = self._network(data)
        if net is None:
            z = params["task.bias"].expand(len(data), -1)
        else:
            z = net(params, getattr(data, self.inputs), record)
        if self.form == "selector":
            return mask_logits(z, data.available)
        kappa = simplex(z[:, :p], data.available)
        a = data.gradients.shape[2]
        if self.modulate_xi:
            xi = symmetric_exp((z[:, p:] @ _symmetric_basis(a)).reshape(-1, a, a))
        else:
            xi = torch.eye(a, dtype=torch.float64).expand(len(data), a, a)
        return -modulated_step(data.gradients, kappa, xi)


class EndToEnd(PolicyClass):
    """One network from the raw observations to the action mean (continuous) or the path logits (selector)."""

    def __init__(self, form: str = "continuous", hidden: Sequence[int] = (32,), activation: str = "tanh",
                 name: str = "end-to-end"):
        self.form = form
        self.likelihood = _likelihood_of(form)
        self.hidden = tuple(hidden)
        self.activation = activation
        self.name = name

    def _network(self, data) -> MLP:
        raw = _need(data, "raw", self.name)
        if self.form == "continuous":
            k = _need(data, "actions", self.name).shape[1]
        else:
            k = _need(data, "gradients", self.name).shape[1]
        return MLP("net", (raw.shape[1], *self.hidden, k), "network", self.activation)

    def layout(self, data):
        return Layout(self._network(data).blocks())

    def outputs(self, params, data, record=None):
        f = self._network(data)(params, data.raw, record)
        return f if self.form == "continuous" else mask_logits(f, data.available)


class LinearContext(PolicyClass):
    """Outputs affine in the context: ``f = W [y; 1]`` — Bayesian linear regression (continuous) or
    multinomial logistic regression over paths (selector)."""

    def __init__(self, form: str = "continuous", name: str = "linear-context"):
        self.form = form
        self.likelihood = _likelihood_of(form)
        self.name = name

    def _network(self, data) -> MLP:
        k = _need(data, "actions", self.name).shape[1] if self.form == "continuous" else data.n_paths
        if k == 0:
            raise DatasetError(f"{self.name} (selector) needs gradients to know the number of paths")
        return MLP("weights", (data.context.shape[1], k), "weights")

    def layout(self, data):
        return Layout(self._network(data).blocks())

    def outputs(self, params, data, record=None):
        f = self._network(data)(params, data.context, record)
        return f if self.form == "continuous" else mask_logits(f, data.available)
