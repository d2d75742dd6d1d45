"""Task-scale policy classes: the project's own networks as likelihoods of recorded choices.

The small classes of :mod:`wtfg.evidence.classes` are closed-form stand-ins. The classes here are
the networks the project trains, scored on the same decisions (issue: evidence at the policies'
own scale):

* :class:`NetworkClass` — any ``torch.nn.Module`` whose ``forward(data)`` gives ``(N, K)`` outputs,
  its parameters flattened into ``θ``. Every ``nn.Linear`` layer the forward pass calls as a module
  (a forward hook sees it) and that has a bias becomes one ``linear`` block ``[W | b]``, which the
  ``kron`` curvature treats by K-FAC; a layer applied at several positions at once (the paths of a
  robot, the robots of a team, the steps of a window) shares its weights across them and counts
  each position as a row of its factors (K-FAC "expand"). Every other parameter (attention's fused
  input projection, layer norms, learned positions) is a ``dense`` block: the ``kron`` structure
  keeps their joint GGN up to :data:`wtfg.evidence.curvature.DENSE_GGN_MAX` parameters and their diagonal above it. Each
  top-level submodule is its own prior group (one evidence-optimal prior precision each); the prior
  is centred on the module's own seeded initialisation, where the fit starts
  (:meth:`NetworkClass.prior_mean`).
* :class:`ModulatorClass` — **world/task**: the trained task factor, a
  :class:`wtfg.modulator.PathModulator` with the selector head, as a likelihood of a robot's path
  choice; it reads the :class:`~wtfg.modulator.ModulatorInput` the policy saw (``data.inputs``,
  recorded by :mod:`wtfg.evidence.decisions`).
* :class:`EndToEndClass` — **end-to-end**: the shipped end-to-end encoders
  (:class:`wtfg.end_to_end.HistoryEncoder`: ``mlp``, ``transformer``, ``mamba``) on the window of
  the last raw observations, then the baselines' 64-unit tanh layer, to the same path logits.

**structure-only** is :class:`wtfg.evidence.classes.StructureOnly` on the recorded path gradients.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

import torch
from torch import nn
from torch.func import functional_call
from torch.nn import functional as F
from wtfg.evidence.classes import PolicyClass, _need
from wtfg.evidence.dataset import DatasetError, PolicyDataset
from wtfg.evidence.likelihoods import CATEGORICAL, mask_logits
from wtfg.evidence.parameters import Block, Layout


def _signature(data: PolicyDataset) -> tuple:
    """The shapes (rows aside) that decide a network's sizes."""
    def shape(t):
        return None if t is None else tuple(t.shape[1:])

    inputs = () if data.inputs is None else tuple((k, shape(v)) for k, v in sorted(data.inputs.items()))
    return shape(data.context), shape(data.raw), shape(data.gradients), inputs


@dataclass
class NormAffine:
    """A recorded layer norm's affine part ``s = x̂ ⊙ γ + β`` (``x̂`` normalised, leading dimension the rows):
    its per-row gradients are exact from the output gradients, ``Σ_t g_t ⊙ x̂_t`` and ``Σ_t g_t``."""

    weight: str | None
    bias: str | None
    xhat: torch.Tensor
    s: torch.Tensor


class _Capture:
    """Sees every ``F.linear(x, W, b)`` and ``F.layer_norm(x, shape, γ, β)`` whose parameters are in ``names``
    (``id → block name``), wherever they are called from: ``nn.Linear``, ``nn.LayerNorm`` and attention's
    fused input and output projections alike.

    With ``record`` a linear call appends ``(name, [x | 1] (rows, in + 1), s (rows, out))`` and a layer
    norm a :class:`NormAffine`; the rest of the pass then runs through ``s``, the tensor the
    curvature differentiates with respect to. It swaps ``torch.nn.functional.linear`` and
    ``layer_norm`` for the duration of a ``with`` block, because ``multi_head_attention_forward``
    calls ``linear`` by that module-level name (a ``TorchFunctionMode`` sees only the attention
    call, not the projections inside it); a test holds that the modulator's attention projections
    are K-FAC blocks.
    """

    def __init__(self, names: dict[int, str], record: list | None = None):
        self.names, self.record = names, record
        self.called: set[str] = set()  # the weights of linear maps seen
        self.normed: set[str] = set()  # the layer norms' parameters seen

    def __enter__(self):
        self._saved = F.linear, F.layer_norm
        linear, layer_norm = self._saved

        def captured_linear(x, weight, bias=None):
            out = linear(x, weight, bias)
            name = self.names.get(id(weight))
            if name is None or bias is None:
                return out
            self.called.add(name)
            if self.record is None:
                return out
            rows = x.reshape(-1, x.shape[-1])
            s = out.reshape(-1, out.shape[-1])
            self.record.append((name, torch.cat([rows, torch.ones_like(rows[:, :1])], dim=1), s))
            return s.view(out.shape)

        def captured_layer_norm(x, normalized_shape, weight=None, bias=None, eps=1e-5):
            w, b = self.names.get(id(weight)), self.names.get(id(bias))
            if (w is None and b is None) or self.record is None:
                self.normed.update(n for n in (w, b) if n is not None)
                return layer_norm(x, normalized_shape, weight, bias, eps)
            xhat = layer_norm(x, normalized_shape, None, None, eps)
            s = xhat * (1.0 if weight is None else weight) + (0.0 if bias is None else bias)
            self.record.append(NormAffine(w, b, xhat, s))
            return s

        F.linear, F.layer_norm = captured_linear, captured_layer_norm
        return self

    def __exit__(self, *exc):
        F.linear, F.layer_norm = self._saved
        return False


class _Built:
    """A built module with its layout: the weight–bias pairs of its affine maps as K-FAC blocks, the rest dense.

    Parameters the outputs do not depend on (a head the likelihood does not read) are left out of ``θ``.
    """

    def __init__(self, module: nn.Module, data: PolicyDataset, group: str):
        self.module = module.double().train()  # train mode: no fused inference path
        named = dict(module.named_parameters())
        with _Capture({id(p): n for n, p in named.items()}) as seen:
            out = module(data.head(min(len(data), 8)))
        used = torch.autograd.grad(out.sum(), list(named.values()), allow_unused=True)
        self.unused = {n for n, g in zip(named, used) if g is None}
        # an affine map F.linear(x, W, b): W = `<m>.weight` (or attention's `<m>.in_proj_weight`), b beside it
        self.pairs: dict[str, tuple[str, str]] = {}
        for wname in sorted(seen.called):
            bname = wname[: -len("weight")] + "bias"
            if bname in named and named[bname].shape == named[wname].shape[:1]:
                self.pairs[wname[: -len("weight")].rstrip("._")] = (wname, bname)  # `embed`, `…self_attn.in_proj`
        owner = {n: block for block, pair in self.pairs.items() for n in pair}
        group_of = getattr(module, "prior_group", lambda name: name.split(".")[0])
        blocks, placed = [], set()
        for pname, param in named.items():
            if pname in self.unused:
                continue
            g = f"{group}/{group_of(pname)}"
            if pname in owner:
                block = owner[pname]
                if block not in placed:
                    placed.add(block)
                    w = named[self.pairs[block][0]]
                    blocks.append(Block(block, (w.shape[0], w.shape[1] + 1), g, "linear"))
            else:
                blocks.append(Block(pname, tuple(param.shape), g, "dense"))
        self.layout = Layout(blocks)
        self.theta0: torch.Tensor | None = None

    def flatten(self) -> torch.Tensor:
        """The module's current parameters as ``θ`` ``(d,)``."""
        parts = []
        for b in self.layout.blocks:
            if b.kind == "linear":
                w, bias = (self.module.get_parameter(n) for n in self.pairs[b.name])
                parts.append(torch.cat([w, bias.unsqueeze(1)], dim=1).reshape(-1))
            else:
                parts.append(self.module.get_parameter(b.name).reshape(-1))
        return torch.cat(parts).detach().to(torch.float64)

    def parameters(self, params: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[int, str]]:
        """``layout.unflatten(θ)`` under the module's own names, and ``id(weight) → block`` of the linear blocks."""
        out, weights = {}, {}
        for b in self.layout.blocks:
            t = params[b.name]
            if b.kind == "linear":
                wname, bname = self.pairs[b.name]
                out[wname], out[bname] = t[:, :-1], t[:, -1]
                weights[id(out[wname])] = b.name
            else:
                out[b.name] = t
                weights[id(t)] = b.name
        return out, weights


class NetworkClass(PolicyClass):
    """A policy class that is a ``torch.nn.Module``: ``θ`` its flattened parameters (module docstring).

    Subclasses give :meth:`build`, a fresh module for data of this shape whose ``forward(data)``
    returns ``(N, K)`` outputs (logits for the ``categorical`` likelihood).

    Args:
        name: the row label in reports.
        likelihood: ``"categorical"`` (path choices) or ``"gaussian"`` (actions).
        group: the prefix of the prior groups (``group/submodule``).
        prior_seed: the seed of the initialisation the prior is centred on (:meth:`prior_mean`).
    """

    def __init__(self, name: str, likelihood: str = CATEGORICAL, group: str = "network", prior_seed: int = 0):
        self.name, self.likelihood, self.group, self.prior_seed = name, likelihood, group, int(prior_seed)
        self._built: dict[tuple, _Built] = {}
        self._by_layout: dict[int, _Built] = {}

    @abstractmethod
    def build(self, data: PolicyDataset) -> nn.Module:
        """A fresh module for ``data`` of this shape (its ``forward(data)`` gives the ``(N, K)`` outputs)."""

    def _get(self, data: PolicyDataset) -> _Built:
        key = _signature(data)
        if key not in self._built:
            with torch.random.fork_rng(devices=[]):  # the same module whatever the caller's random state
                torch.manual_seed(0)
                module = self.build(data)
            built = _Built(module, data, self.group)
            self._built[key] = built
            self._by_layout[id(built.layout)] = built
        return self._built[key]

    def layout(self, data):
        return self._get(data).layout

    def prior_mean(self, layout):
        """``θ₀``: the module's own initialisation (``reset_parameters`` of every layer) from :attr:`prior_seed`.

        The prior ``N(θ₀, diag(α)⁻¹)`` is centred on a fixed draw of the network's initialisation (chosen
        before any data, so the evidence stays a proper marginal likelihood): directions the decisions
        do not determine stay at ``θ₀`` and cost nothing, where a prior at zero would charge
        ``½ α ‖θ_init‖²`` for the initial weights of every unused unit.
        """
        built = self._by_layout.get(id(layout))
        if built is None:
            raise ValueError(f"{self.name}: prior_mean() takes a layout made by this class's layout(data)")
        if built.theta0 is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.prior_seed)
                for m in built.module.modules():  # attention resets its fused projections in `_reset_parameters`
                    reset = getattr(m, "reset_parameters", None) or getattr(m, "_reset_parameters", None)
                    if m is not built.module and reset is not None:
                        reset()
            built.theta0 = built.flatten()
        return built.theta0.clone()

    def initial(self, layout, generator):
        """The fit starts at the prior mean (the seeded initialisation; ``generator`` is not used)."""
        return self.prior_mean(layout)

    def outputs(self, params, data, record=None):
        built = self._get(data)
        values, weights = built.parameters(params)
        if record is None:
            return functional_call(built.module, values, (data,))
        with _Capture(weights, record):
            return functional_call(built.module, values, (data,))


def modulator_input(data: PolicyDataset):
    """The :class:`wtfg.modulator.ModulatorInput` of ``data.inputs`` (one team per row)."""
    from wtfg.modulator import ModulatorInput

    x = data.inputs
    missing = [k for k in ("robots", "context", "paths", "robot_mask", "path_mask", "robot") if x is None or k not in x]
    if missing:
        raise DatasetError(f"the modulator class reads inputs {missing}, which this dataset does not have; record the "
                           "decisions with wtfg.evidence.decisions.record_decisions")
    return ModulatorInput(x["robots"], x["context"], x["paths"], x["robot_mask"].bool(), x["path_mask"].bool())


class _ModulatorScorer(nn.Module):
    def __init__(self, modulator: nn.Module):
        super().__init__()
        self.modulator = modulator

    @staticmethod
    def prior_group(name: str) -> str:  # the modulator's branches: path_encoder, robot_branch, …, head
        return name.split(".")[1]

    def forward(self, data: PolicyDataset) -> torch.Tensor:
        logits = self.modulator.path_logits(modulator_input(data))
        rows = torch.arange(len(data))
        return mask_logits(logits[rows, data.inputs["robot"].long()], data.available)


class ModulatorClass(NetworkClass):
    """**world/task**: a :class:`wtfg.modulator.PathModulator`'s selector as the likelihood of a robot's path choice.

    Args:
        make_modulator: a fresh modulator (e.g. the search task's ``modulator(steepest_prior=None)``,
            appendix B.1's selector); its parameters are ``θ``, each of its branches a prior group.
        name: the row label.
    """

    def __init__(self, make_modulator, name: str = "world/task"):
        super().__init__(name, CATEGORICAL, group="task")
        self.make_modulator = make_modulator

    def build(self, data):
        modulator_input(data.head(1))
        return _ModulatorScorer(self.make_modulator())


class WindowLSTM(nn.Module):
    """The ``rnn`` baseline's recurrence (``RecurrentPPO``'s one-layer LSTM on the observations) run over a
    ``(B, W, F)`` window from a zero state, to its last hidden state ``(B, H)``: ``torch.nn.LSTM``'s
    equations with its gates as two affine maps, so that K-FAC sees them (one row per time step)."""

    def __init__(self, features: int, hidden: int):
        super().__init__()
        self.hidden = hidden
        self.input_gates = nn.Linear(features, 4 * hidden)
        self.hidden_gates = nn.Linear(hidden, 4 * hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = obs.new_zeros(obs.shape[0], self.hidden)
        c = torch.zeros_like(h)
        x = self.input_gates(obs)
        for t in range(obs.shape[1]):
            i, f, g, o = (x[:, t] + self.hidden_gates(h)).chunk(4, dim=-1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
        return h


END_TO_END_KINDS = ("mlp", "mamba", "transformer", "lstm")
"""The encoders :class:`EndToEndClass` takes: the shipped window encoders and ``lstm`` (:class:`WindowLSTM`)."""


class _EndToEndScorer(nn.Module):
    def __init__(self, kind: str, features: int, window: int, paths: int, hidden: int):
        from wtfg.end_to_end import HistoryEncoder

        super().__init__()
        self.window, self.features = window, features
        self.encoder = (WindowLSTM(features, hidden) if kind == "lstm"
                        else HistoryEncoder(kind, features, window, hidden))
        self.head = nn.Sequential(nn.Linear(hidden, 64), nn.Tanh(), nn.Linear(64, paths))

    def forward(self, data: PolicyDataset) -> torch.Tensor:
        windows = data.raw.view(len(data), self.window, self.features)
        return mask_logits(self.head(self.encoder(windows)), data.available)


class EndToEndClass(NetworkClass):
    """**end-to-end**: a shipped end-to-end encoder on the raw observation window, to the path logits.

    ``data.raw`` holds each row's last ``window`` raw observations flattened, oldest first (zeros
    before an episode's first, as ``VecFrameStack`` gives the baselines).

    Args:
        kind: the encoder, one of :data:`END_TO_END_KINDS` (the shipped window encoders of
            :data:`wtfg.end_to_end.ENCODERS`, and ``lstm`` for the ``rnn`` baseline's recurrence).
        window: observations per row (the baselines' :data:`wtfg.end_to_end.WINDOW`).
        hidden: the encoder's width (the baselines' :data:`wtfg.end_to_end.HIDDEN`).
    """

    def __init__(self, kind: str = "mlp", window: int | None = None, hidden: int | None = None,
                 name: str | None = None):
        from wtfg.end_to_end import HIDDEN, WINDOW

        if kind not in END_TO_END_KINDS:
            raise ValueError(f"kind must be one of {END_TO_END_KINDS}, got {kind!r}")
        super().__init__(name or f"end-to-end[{kind}]", CATEGORICAL, group="network")
        self.kind, self.window, self.hidden = kind, window or WINDOW, hidden or HIDDEN

    def build(self, data):
        raw = _need(data, "raw", self.name)
        if raw.shape[1] % self.window:
            raise DatasetError(f"{self.name}: raw has {raw.shape[1]} columns, not a window of {self.window} "
                               "observations; record with the same window")
        return _EndToEndScorer(self.kind, raw.shape[1] // self.window, self.window, data.n_paths, self.hidden)


class _SelectorScorer(nn.Module):
    def __init__(self, selector: nn.Module):
        super().__init__()
        self.selector = selector

    @staticmethod
    def prior_group(name: str) -> str:  # one group per layer of the selector's MLP: layer0, layer2, layer4
        return f"layer{name.split('.')[2]}"

    def forward(self, data: PolicyDataset) -> torch.Tensor:
        features = _need_input(data, "features", "the arm selector class")
        return mask_logits(self.selector.net(features), data.available)


class ArmSelectorClass(NetworkClass):
    """**world/task** for the handover: the LD selector (:class:`wtfg.modulator.ArmSelector`, one MLP shared by
    both arms) on its own per-arm features, as the likelihood of the arm's choice among the candidates and
    "stay" (``data.inputs["features"]``; ``data.available`` masks the invalid candidates).

    Args:
        make_selector: a fresh selector (the handover's ``learned.selector``); its parameters are ``θ``.
        name: the row label.
    """

    def __init__(self, make_selector, name: str = "world/task"):
        super().__init__(name, CATEGORICAL, group="task")
        self.make_selector = make_selector

    def build(self, data):
        features = _need_input(data.head(1), "features", self.name)
        selector = self.make_selector()
        width = selector.net[0].in_features
        if features.shape[1] != width or data.n_paths != selector.net[-1].out_features:
            raise DatasetError(f"{self.name}: the selector reads {width} features and scores "
                               f"{selector.net[-1].out_features} choices; the data has {features.shape[1]} and "
                               f"{data.n_paths}")
        return _SelectorScorer(selector)


def _need_input(data: PolicyDataset, key: str, who: str) -> torch.Tensor:
    if data.inputs is None or key not in data.inputs:
        raise DatasetError(f"{who} reads inputs[{key!r}], which this dataset does not have; record the decisions "
                           "with the task's recorder (e.g. wtfg.tasks.handover.evidence.record_handover_decisions)")
    return data.inputs[key]
