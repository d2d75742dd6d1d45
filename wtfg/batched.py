r"""A batched torch backend: ``B`` independent copies of one AICON graph advance in one computation.

:class:`BatchedGraph` holds, per estimator, ``B`` beliefs — mean ``(B, n)``, covariance
``(B, n, n)`` — and steps them together. Each estimator's update is the torch twin's
(:mod:`wtfg.surrogate`) on a leading batch dimension: the same functions, not a copy of them,

.. math::

    μ^-_b = f(μ_b, u_b), \quad P^-_b = F_b P_b F_b^T + Q, \quad
    r_{jb}, H_{jb} = h_j, ∂h_j/∂x \text{ at } (μ^-_b, v_{jb}), \quad
    R_{jb} = R_j + \sum_{k \ne \text{slot}} J_{kb} Σ_{kb} J_{kb}^T,

    K_b = P^-_b H_b^T (H_b P^-_b H_b^T + R_b)^{-1}, \quad
    μ^+_b = μ^-_b - K_b r_b, \quad P^+_b = P^-_b - K_b H_b P^-_b ,

one Gauss–Newton (EKF) step linearised at the predicted mean, exactly what the GTSAM backend's
filter (``lag=None``) computes and, on linear factors, what its fixed-lag smoother reports.
Estimators update in ``structure.order``; an interconnection's other inputs are read as in
:meth:`wtfg.AiconGraph.step` (this step's posterior of an earlier estimator, the current belief
of a later one), their uncertainty folded into ``R`` per copy.

**Missing and gated readings, per copy.** A sensor's ``(B, m)`` readings carry a NaN (or
infinite) row for a copy that has none this step (or pass ``present=``). An interconnection
reading a sensor is missing in the copies without that reading; a reading that fails the χ²
innovation gate (``ε_b = r_bᵀ S_b⁻¹ r_b`` beyond the ``gate`` quantile of ``χ²(m)``, with the
same :data:`wtfg.graph.REACQUIRE` rule, counted per copy) is rejected in that copy only. Such
a factor enters copy ``b`` with ``r = 0``, ``H = 0``, ``R = I`` (:func:`wtfg.surrogate.correct`),
so ``K_b``'s columns for it vanish and copy ``b``'s step is the step without it.

**Goals, per copy.** A goal's cost is written for one copy's beliefs (mean ``(n,)``, cov
``(n, n)``). It is evaluated on all copies with :func:`torch.func.vmap`; a cost ``vmap`` cannot
trace (data-dependent Python control flow, ``.item()``, in-place writes to its inputs) is
evaluated copy by copy in a loop instead, decided once per goal (:attr:`BatchedGraph.goal_modes`).
Availability likewise (a Python ``bool`` is the common case, so usually the loop).

**Gradient paths, per copy.** The paths are :func:`wtfg.paths.enumerate_paths`' and are chained
by the same code as the single graph's (:func:`wtfg.paths._goal_term`,
:func:`wtfg.paths._chain_grads`): the cost chained back is ``Σ_b [avail_b] g_b``, and because no
copy's cost depends on another copy's actions or estimates, each ``(B, d_a)`` gradient row is
that copy's own ``∇ᵖ_a g``. A copy whose goal is unavailable gets zero rows.

A step is all or nothing: the state changes only when the whole step (updates, goals, paths)
succeeded.

Timings (``benchmarks/bench_batched.py``) are in ``benchmarks/README.md``.

Example:
    >>> import torch
    >>> from wtfg.factors import DirectMeasurement, Velocity
    >>> import wtfg
    >>> world = wtfg.Graph().add(
    ...     wtfg.Action("v", 2), wtfg.Sensor("p", 2, 0.01),
    ...     wtfg.RecursiveEstimator("x", 2, ([0, 0], [1, 1]), Velocity("v", 0.1), process_noise=1e-3),
    ...     DirectMeasurement("x_p", "x", "p", 2),
    ...     wtfg.Goal("home", ("x",), lambda x: (x.mean ** 2).sum()),
    ... ).build()
    >>> batch = BatchedGraph(world, batch=4)
    >>> z = torch.ones(4, 2, dtype=torch.float64)
    >>> z[1] = float("nan")  # copy 1 has no reading this step
    >>> out = batch.step({"p": z}, {"v": torch.zeros(4, 2, dtype=torch.float64)})
    >>> out.beliefs["x"].mean.shape, out.paths.stacked().shape
    (torch.Size([4, 2]), torch.Size([4, 1, 2]))
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

from wtfg.belief import DTYPE, Belief, as_tensor
from wtfg.estimation import EstimationError
from wtfg.graph import REACQUIRE, StepResult, chi2_quantile, gate_rule, gated_interconnections
from wtfg.paths import GradientPath, PathGradients, _chain_grads, _check_finite, _goal_term, enumerate_paths
from wtfg.surrogate import TwinFactor, action_leaves, correct, linearize, predict
from wtfg.wiring import GraphError, Wiring, _unknown, _UnknownNameError


@dataclass(frozen=True)
class BatchedActionPaths:
    """The paths ending in one action, stacked over the copies.

    Attributes:
        paths: the ``P_a`` paths.
        gradients: ``(B, P_a, d_a)`` their gradients, copy by copy.
        available: ``(B, P_a)`` bool, False where the path's goal is unavailable in that copy.
    """

    action: str
    paths: tuple[GradientPath, ...]
    gradients: torch.Tensor
    available: torch.Tensor


@dataclass(frozen=True)
class BatchedPathGradients:
    """Per-copy gradients of every path, aligned with :attr:`BatchedGraph.paths`.

    Attributes:
        paths: the ``P`` paths.
        gradients: one ``(B, d_a)`` tensor per path.
        available: one ``(B,)`` bool tensor per path (its goal's availability in each copy).
    """

    paths: tuple[GradientPath, ...]
    gradients: tuple[torch.Tensor, ...]
    available: tuple[torch.Tensor, ...]
    _split: dict = field(default_factory=dict, repr=False, compare=False)

    def stacked(self) -> torch.Tensor:
        """``(B, P, d)`` every path's gradient (all actions of one dimension ``d``; else :meth:`for_action`)."""
        dims = {g.shape[1] for g in self.gradients}
        if len(dims) > 1:
            raise ValueError(f"the paths end in actions of different dimensions {sorted(dims)}: stack them per action "
                             "with for_action(name)")
        return torch.stack(self.gradients, 1)

    def availability(self) -> torch.Tensor:
        """``(B, P)`` bool: each path's availability in each copy."""
        return torch.stack(self.available, 1)

    def for_action(self, action: str) -> BatchedActionPaths:
        """The paths ending in ``action``: ``(B, P_a, d_a)`` gradients and ``(B, P_a)`` availability."""
        idx = [i for i, p in enumerate(self.paths) if p.action == action]
        if not idx:
            raise KeyError(f"no gradient path ends in action '{action}'")
        return BatchedActionPaths(action, tuple(self.paths[i] for i in idx),
                                  torch.stack([self.gradients[i] for i in idx], 1),
                                  torch.stack([self.available[i] for i in idx], 1))

    def actions(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(p.action for p in self.paths))

    def copy(self, b: int) -> PathGradients:
        """Copy ``b``'s paths as the single graph's :class:`wtfg.PathGradients` (for the one-copy rules)."""
        if not self._split:  # every copy is read in a rollout round: split the tensors once, not per copy
            self._split["gradients"] = list(zip(*(g.unbind(0) for g in self.gradients))) if self.gradients else None
            self._split["available"] = (torch.stack(self.available, 1).tolist() if self.available else None)
        grads, avail = self._split["gradients"], self._split["available"]
        return PathGradients(self.paths, grads[b] if grads else (), tuple(avail[b]) if avail else ())


@dataclass(frozen=True)
class BatchedStepResult:
    """What one batched control step produced, copy by copy.

    Attributes:
        step: ``(B,)`` each copy's step index since its last reset (1 after its first step).
        beliefs: estimator → belief with mean ``(B, n)`` and cov ``(B, n, n)``.
        goal_costs: goal → ``(B,)`` cost.
        goal_available: goal → ``(B,)`` bool.
        paths: the per-copy path gradients (``None`` without gradients).
        rejected: gated interconnection → ``(B,)`` bool, True where its reading failed the gate this step.
    """

    step: torch.Tensor
    beliefs: dict[str, Belief]
    goal_costs: dict[str, torch.Tensor]
    goal_available: dict[str, torch.Tensor]
    paths: BatchedPathGradients | None
    rejected: dict[str, torch.Tensor]
    _split: dict = field(default_factory=dict, repr=False, compare=False)

    def copy(self, b: int) -> StepResult:
        """Copy ``b``'s result as the single graph's :class:`wtfg.StepResult`."""
        s = self._split
        if not s:  # every copy is read in a rollout round: split the tensors once, not per copy
            s["step"] = self.step.tolist()
            s["beliefs"] = {n: (v.mean.unbind(0), v.cov.unbind(0)) for n, v in self.beliefs.items()}
            s["costs"] = {g: c.tolist() for g, c in self.goal_costs.items()}
            s["available"] = {g: a.tolist() for g, a in self.goal_available.items()}
            s["rejected"] = {n: r.tolist() for n, r in self.rejected.items()}
        return StepResult(
            int(s["step"][b]),
            {n: Belief(m[b], c[b]) for n, (m, c) in s["beliefs"].items()},
            {g: float(c[b]) for g, c in s["costs"].items()},
            {g: bool(a[b]) for g, a in s["available"].items()},
            None if self.paths is None else self.paths.copy(b),
            (),
            tuple(n for n, r in s["rejected"].items() if r[b]),
        )


def steepest_actions(paths: BatchedPathGradients, gain: float, graph: BatchedGraph) -> dict[str, torch.Tensor]:
    """The absolute steepest-path rule for every copy at once: per action ``a_b = clip(-w ∇^{p*_b})``.

    ``p*_b`` is copy ``b``'s available path of largest gradient norm (zero where none is), as
    :class:`wtfg.rules.Steepest` (``incremental=False``) picks it for one copy.
    """
    out = {}
    for a in paths.actions():
        ap = paths.for_action(a)
        norms = ap.gradients.norm(dim=2).masked_fill(~ap.available, -1.0)
        best = norms.argmax(1)
        g = ap.gradients[torch.arange(graph.batch), best]
        step = torch.where((norms.max(1).values >= 0)[:, None], gain * g, 0.0)
        act = graph.structure.actions[a]
        lo, hi = getattr(act, "_low", None), getattr(act, "_high", None)
        out[a] = torch.clamp(-step, min=lo, max=hi) if lo is not None or hi is not None else -step
    return out


class BatchedGraph:
    """``batch`` independent copies of a built graph, stepped together in torch (module docstring).

    Args:
        graph: a built :class:`wtfg.AiconGraph`, a :class:`wtfg.Graph` builder or its wiring.
        batch: the number of copies ``B``.
        iterations: Gauss–Newton steps per update (default 1: the EKF step above, what the GTSAM
            filter computes). With ``k > 1`` each update is an iterated EKF: the factors are
            relinearised at the updated mean, ``μ_{i+1} = μ⁻ − K_i (r_i + H_i (μ⁻ − μ_i))``, and
            the covariance and gradient paths are those of the last iterate (autograd through all
            of them): closer to what GTSAM's fixed-lag smoother reports on a strongly nonlinear
            factor met from a broad prior (a range–bearing sighting), where one step is poor.
    """

    def __init__(self, graph, batch: int, iterations: int = 1):
        from wtfg.graph import Graph

        if isinstance(graph, Graph):
            structure = Wiring.resolve(graph)
        elif isinstance(graph, Wiring):
            structure = graph
        elif isinstance(getattr(graph, "structure", None), Wiring):
            structure = graph.structure
        else:
            raise TypeError(f"BatchedGraph needs a built AiconGraph, a Graph or its Wiring, got {type(graph).__name__}")
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"BatchedGraph: batch is the number of copies, a positive integer; got {batch!r}")
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
            raise ValueError(f"BatchedGraph: iterations is the number of Gauss–Newton steps per update, a positive "
                             f"integer (1: the EKF, GTSAM's filter); got {iterations!r}")
        tracked = [n for n, e in structure.estimators.items() if e.cross_covariances]
        if tracked:
            raise ValueError(f"BatchedGraph: the estimators {tracked} track cross-covariances "
                             "(RecursiveEstimator(cross_covariances=True)), which only the GTSAM backend does; "
                             "build with backend='gtsam' or turn the option off")
        self.structure = structure
        self.batch = batch
        self.iterations = iterations
        self.order = structure.order
        self.paths = enumerate_paths(structure)
        self._on_path = {n for p in self.paths for n in p.trace[1:-1]}
        self._gated = gated_interconnections(structure)
        self._elementwise = self._elementwise_estimators() if iterations == 1 else set()
        """Estimators whose covariance stays diagonal (:meth:`_elementwise_estimators`): updated component by
        component instead of with dense ``n × n`` algebra (the search map's 25-cell bands)."""
        self.goal_modes: dict[str, str] = {}
        """Goal → how its cost is evaluated over the copies: ``"vmap"`` or ``"loop"`` (decided at its first use)."""
        self._avail_modes: dict[str, str] = {}
        self._warned: set[str] = set()
        self.reset()

    @property
    def sensors(self):
        return self.structure.sensors

    @property
    def actions(self):
        return self.structure.actions

    @property
    def goals(self):
        return self.structure.goals

    # ------------------------------------------------------------------------------------------
    # State
    # ------------------------------------------------------------------------------------------

    def reset(self, envs=None, priors: Mapping[str, Belief] | None = None) -> None:
        """Restart copies from their priors: all of them, or those where ``envs`` (``(B,)`` bool, or indices) is set.

        ``priors``: estimator → a belief to restart from instead of the spec's prior (mean ``(n,)``
        or ``(B, n)``, cov ``(n, n)`` or ``(B, n, n)``; the reset copies' rows are used).
        """
        B = self.batch
        mask = self._envs(envs)
        priors = priors or {}
        for n in priors:
            if n not in self.structure.estimators:
                raise _UnknownNameError(_unknown("a prior", n, self.structure.estimators, "an estimator"))
        if envs is None:
            self.mean, self.cov = {}, {}
            self.step_count = torch.zeros(B, dtype=torch.long)
            self.rejections = {k: torch.zeros(B, dtype=torch.long) for k in self._gated}
            """Readings each gated interconnection has rejected, per copy, since its last reset."""
            self._in_row = {k: torch.zeros(B, dtype=torch.long) for k in self._gated}
        for n, spec in self.structure.estimators.items():
            p = priors.get(n, spec.prior)
            m = as_tensor(p.mean).expand(B, spec.dim)
            c = as_tensor(p.cov).expand(B, spec.dim, spec.dim)
            if n in priors and n in self._elementwise and not bool((c == torch.diag_embed(
                    torch.diagonal(c, dim1=-2, dim2=-1))).all()):
                self._elementwise.discard(n)  # a correlated prior: the dense update from now on
            if envs is None:
                self.mean[n], self.cov[n] = m.clone(), c.clone()
            else:
                self.mean[n] = torch.where(mask[:, None], m, self.mean[n])
                self.cov[n] = torch.where(mask[:, None, None], c, self.cov[n])
        if envs is not None:
            self.step_count = torch.where(mask, 0, self.step_count)
            for k in self._gated:
                self.rejections[k] = torch.where(mask, 0, self.rejections[k])
                self._in_row[k] = torch.where(mask, 0, self._in_row[k])

    def _envs(self, envs) -> torch.Tensor:
        B = self.batch
        if envs is None:
            return torch.ones(B, dtype=torch.bool)
        t = torch.as_tensor(envs)
        if t.dtype == torch.bool:
            if t.shape != (B,):
                raise ValueError(f"reset(envs=...): a mask needs shape ({B},) (one flag per copy), "
                                 f"got {tuple(t.shape)}")
            return t
        idx = t.reshape(-1).long()
        if len(idx) and (int(idx.min()) < 0 or int(idx.max()) >= B):
            raise ValueError(f"reset(envs=...): copy indices must lie in [0, {B}), got {idx.tolist()}")
        mask = torch.zeros(B, dtype=torch.bool)
        mask[idx] = True
        return mask

    @property
    def beliefs(self) -> dict[str, Belief]:
        """Estimator → belief over all copies: mean ``(B, n)``, cov ``(B, n, n)``."""
        return {n: Belief(self.mean[n], self.cov[n]) for n in self.order}

    def belief(self, name: str, b: int) -> Belief:
        """Copy ``b``'s belief of estimator ``name``: mean ``(n,)``, cov ``(n, n)``."""
        return Belief(self.mean[name][b], self.cov[name][b])

    # ------------------------------------------------------------------------------------------
    # One step
    # ------------------------------------------------------------------------------------------

    def step(self, measurements: Mapping[str, object], actions: Mapping[str, object] | None = None, *,
             present: Mapping[str, object] | None = None, gradients: bool = True, envs=None) -> BatchedStepResult:
        """Advance every copy (or the copies ``envs``) one control step.

        Args:
            measurements: sensor → ``(B, m)`` readings; a row with a NaN or infinite entry, an absent
                sensor or ``None`` means no reading in that copy (or all copies).
            actions: action → ``(B, d)`` applied since the previous step (absent: zero).
            present: optional sensor → ``(B,)`` bool, False where a copy has no reading (combined with
                the NaN rows).
            gradients: compute the per-copy path gradients.
            envs: step only these copies (``(B,)`` bool, or indices): the inputs then have one row per
                stepped copy, in increasing copy order (``k`` rows instead of ``B``), and so has the
                result; the other copies are left exactly as they were (not even predicted). What a
                vector of environments needs whose episodes end at different steps.
        """
        if envs is not None:
            return self._step_subset(self._envs(envs).nonzero().flatten(), measurements, actions, present, gradients)
        z, have = self._measurements(measurements, present or {})
        u = self._actions(actions or {})
        in_row = {k: v.clone() for k, v in self._in_row.items()}
        rejected = {k: torch.zeros(self.batch, dtype=torch.bool) for k in self._gated}
        fused = gradients and bool(self.paths)
        current = {n: Belief(self.mean[n], self.cov[n]) for n in self.order}
        twins: dict[str, Belief] = {}
        leaves: dict[str, dict] = {}
        for n in self.order:
            belief, store = self._update(n, z, have, u, current, twins if fused else None, in_row, rejected)
            current[n] = belief.detach()
            if fused and n in self._on_path:
                twins[n], leaves[n] = belief, store
        beliefs = current
        with torch.no_grad():
            avail = {g.name: self._available(g, beliefs) for g in self.goals.values()}
        paths = None
        if fused:
            with torch.enable_grad():
                costs, paths = self._paths(beliefs, twins, leaves, avail)
        else:
            with torch.no_grad():
                costs = {g.name: self._cost(g, [beliefs[k] for k in g.inputs]) for g in self.goals.values()}
            self._check_goals(costs)
        # commit (nothing above touched the state)
        self.mean = {n: b.mean for n, b in beliefs.items()}
        self.cov = {n: b.cov for n, b in beliefs.items()}
        self.step_count = self.step_count + 1
        self._in_row = in_row
        for k, r in rejected.items():
            self.rejections[k] = self.rejections[k] + r
        self._warn(rejected)
        return BatchedStepResult(self.step_count, dict(beliefs), costs, avail, paths, rejected)

    def _step_subset(self, idx, measurements, actions, present, gradients) -> BatchedStepResult:
        """:meth:`step` on the copies ``idx`` alone: a view of ``len(idx)`` copies is stepped and its state
        written back into those rows (the view shares the goal modes and the warnings)."""
        if len(idx) == 0:
            raise ValueError("step(envs=...): no copy selected; step at least one copy (or leave envs out)")
        view = copy.copy(self)
        view.batch = len(idx)
        view.mean = {n: m[idx] for n, m in self.mean.items()}
        view.cov = {n: c[idx] for n, c in self.cov.items()}
        view.step_count = self.step_count[idx]
        view.rejections = {k: r[idx] for k, r in self.rejections.items()}
        view._in_row = {k: r[idx] for k, r in self._in_row.items()}
        out = view.step(measurements, actions, present=present, gradients=gradients)
        # commit into the rows of idx (out of place: tensors handed out before stay as they were)
        self.mean = {n: m.index_copy(0, idx, view.mean[n]) for n, m in self.mean.items()}
        self.cov = {n: c.index_copy(0, idx, view.cov[n]) for n, c in self.cov.items()}
        self.step_count = self.step_count.index_copy(0, idx, view.step_count)
        self.rejections = {k: r.index_copy(0, idx, view.rejections[k]) for k, r in self.rejections.items()}
        self._in_row = {k: r.index_copy(0, idx, view._in_row[k]) for k, r in self._in_row.items()}
        return out

    def _update(self, name, z, have, u, current, twins, in_row, rejected) -> tuple[Belief, dict]:
        """One estimator's update on every copy; with ``twins`` and ``name`` on a path, with autograd
        (the driving actions and the live estimates it reads enter as leaves, returned in the store)."""
        spec = self.structure.estimators[name]
        if name in self._elementwise:
            return self._update_elementwise(name, z, have, current, in_row, rejected), {}
        twin = twins is not None and name in self._on_path
        with torch.set_grad_enabled(twin):
            act, store = action_leaves(u, self.structure.drives[name]) if twin else (u, {})
            controls = [act[a] for a in spec.process.controls]
            mean_pred, cov_pred = predict(spec, current[name], controls)
            linearized, masks, factors = [], [], []
            for ic, slot in self.structure.feeds[name]:
                ok = self._present(ic, have)
                if not bool(ok.any()):
                    continue
                values, covs = self._inputs(ic, z, act, current, twins if twin else None, store)
                r, H, R = linearize(TwinFactor(ic, slot, values, covs), mean_pred, batched=True)
                if ic.name in self._gated:
                    ok = self._gate(ic, r.detach(), H.detach(), cov_pred.detach(), R.detach(), ok, in_row, rejected)
                    if not bool(ok.any()):
                        continue
                linearized.append((r, H, R))
                masks.append(ok)
                factors.append(TwinFactor(ic, slot, values, covs))
            belief = correct(mean_pred, cov_pred, linearized, masks)
            for _ in range(self.iterations - 1):  # iterated EKF: relinearise at the updated mean
                x = belief.mean
                relinearized = []
                for f in factors:
                    r, H, R = linearize(f, x, batched=True)
                    relinearized.append((r + (H @ (mean_pred - x).unsqueeze(-1)).squeeze(-1), H, R))
                belief = correct(mean_pred, cov_pred, relinearized, masks)
        self._check_estimate(name, belief.mean, belief.cov.flatten(1))
        return belief, store

    def _present(self, ic, have) -> torch.Tensor:
        """``(B,)`` the copies that have every sensor ``ic`` reads this step."""
        ok = torch.ones(self.batch, dtype=torch.bool)
        for k in ic.inputs:
            if k in have:
                ok = ok & have[k]
        return ok

    def _check_estimate(self, name, mean, cov) -> None:
        """Refuse a non-finite updated estimate (``mean (B, n)``, ``cov`` flattened per copy), naming the copies."""
        bad = ~(torch.isfinite(mean).all(1) & torch.isfinite(cov).all(1))
        if bool(bad.any()):
            used = [ic.name for ic, _ in self.structure.feeds[name]]
            raise EstimationError(
                f"estimator '{name}' (dim {self.structure.estimators[name].dim}) has a non-finite estimate in copies "
                f"{bad.nonzero().flatten().tolist()} after its update; interconnections it reads: {used}. Check "
                "those copies' readings and factors (an ill-posed update, or an outlier past an ungated "
                "interconnection?); the step was undone"
            )

    def _elementwise_estimators(self) -> set[str]:
        """The estimators whose covariance stays diagonal: a :class:`wtfg.Static` process with a diagonal process
        noise and prior, off every gradient path, fed only by interconnections elementwise in it
        (:meth:`wtfg.Interconnection.elementwise`) whose other inputs are sensors of diagonal noise. For them
        ``P⁻``, every ``H`` and ``R`` are diagonal, so the update below is the dense one component by component."""
        from wtfg.components import Static

        def diagonal(c):
            return bool((c == torch.diag(torch.diagonal(c))).all())

        out = set()
        for name, spec in self.structure.estimators.items():
            feeds = self.structure.feeds[name]
            if (type(spec.process) is not Static or name in self._on_path or not feeds
                    or not diagonal(spec.Q) or not diagonal(as_tensor(spec.prior.cov))):
                continue
            if all(ic.elementwise(slot) and all(
                    k in self.sensors and diagonal(self.sensors[k].cov) for i, k in enumerate(ic.inputs) if i != slot)
                   for ic, slot in feeds):
                out.add(name)
        return out

    def _update_elementwise(self, name, z, have, current, in_row, rejected) -> Belief:
        """:meth:`_update` of an estimator of :attr:`_elementwise`, on its variances ``(B, n)``: per component
        ``S = h² P⁻ + R``, ``K = P⁻ h / S``, ``μ⁺ = μ⁻ − K r``, ``P⁺ = P⁻ − K h P⁻`` (factor after factor; each
        copy's missing or gated ones skipped), the gate's ``ε = Σ r² / S``."""
        from wtfg.interconnection import folded_variances

        spec = self.structure.estimators[name]
        mean = current[name].mean
        var = torch.diagonal(current[name].cov, dim1=-2, dim2=-1) + torch.diagonal(spec.Q)
        for ic, slot in self.structure.feeds[name]:
            ok = self._present(ic, have)
            if not bool(ok.any()):
                continue
            at = [mean if i == slot else z[k] for i, k in enumerate(ic.inputs)]
            r, jac = ic.linearize(*at)
            h = torch.diagonal(jac[slot], dim1=-2, dim2=-1)
            R = folded_variances(ic, slot, at, [None if i == slot else self.sensors[k].cov
                                                for i, k in enumerate(ic.inputs)], jac)
            S = h * var * h + R
            if ic.name in self._gated:
                finite = torch.isfinite(r).all(1) & torch.isfinite(h).all(1)
                S_ok = torch.where(finite[:, None], S, 1.0)
                nis = (torch.where(finite[:, None], r, 0.0) ** 2 / S_ok).sum(1)
                ok = self._judge(ic, nis, ok, ok & finite & (S_ok != 0).all(1), in_row, rejected)
                if not bool(ok.any()):
                    continue
            hp = h * var
            K = hp / S
            mean = torch.where(ok[:, None], mean - K * r, mean)
            var = torch.where(ok[:, None], var - K * hp, var)
        self._check_estimate(name, mean, var)
        return Belief(mean, torch.diag_embed(var))

    def _inputs(self, ic, z, act, current, twins, store):
        """``(values, covs)`` of ``ic``'s inputs over the copies; with ``twins``, an estimate whose twin was
        built this step enters as a leaf belief (added to ``store``)."""
        values, covs = [], []
        for k in ic.inputs:
            if k in self.sensors:
                values.append(z[k])
                covs.append(self.sensors[k].cov)
            elif k in self.actions:
                values.append(act[k])
                covs.append(None)
            else:
                b = current[k]
                if twins is not None and k in twins:
                    if k not in store:
                        store[k] = Belief(b.mean.detach().requires_grad_(True), b.cov.detach().requires_grad_(True))
                    b = store[k]
                values.append(b.mean)
                covs.append(b.cov)
        return tuple(values), tuple(covs)

    def _gate(self, ic, r, H, P, R, ok, in_row, rejected) -> torch.Tensor:
        """Copy by copy, the gate's rule (:func:`wtfg.graph.gate_rule`, the single graph's too) on the copies in
        ``ok``; a non-finite residual or Jacobian, or a singular ``S``, is admitted. Returns the admitted
        copies; updates ``in_row`` and ``rejected``."""
        finite = torch.isfinite(r).all(1) & torch.isfinite(H).flatten(1).all(1)
        S = H @ P @ H.mT + R
        eye = torch.eye(ic.dim, dtype=S.dtype)
        S = torch.where(finite[:, None, None], S, eye)
        sol, info = torch.linalg.solve_ex(S, torch.where(finite[:, None], r, 0.0).unsqueeze(-1))
        nis = (r * sol.squeeze(-1)).sum(1)
        return self._judge(ic, nis, ok, ok & finite & (info == 0), in_row, rejected)

    def _judge(self, ic, nis, ok, judged, in_row, rejected) -> torch.Tensor:
        """The gate's rule (:func:`wtfg.graph.gate_rule`) on the normalised innovations ``nis`` of the copies
        ``judged``; returns the copies of ``ok`` admitted, updates ``in_row`` and ``rejected``."""
        reject, reacquire, count = gate_rule(nis.numpy(), judged.numpy(), chi2_quantile(self._gated[ic.name], ic.dim),
                                             in_row[ic.name].numpy())
        reject, reacquire = torch.from_numpy(reject), torch.from_numpy(reacquire)
        in_row[ic.name] = torch.from_numpy(np.asarray(count, dtype=np.int64))
        rejected[ic.name] = rejected[ic.name] | reject
        if bool(reacquire.any()):
            self._note(ic.name, f"accepted a reading after {REACQUIRE} rejected in a row, to re-acquire, in copies "
                                f"{reacquire.nonzero().flatten().tolist()}")
        return ok & ~reject

    # ------------------------------------------------------------------------------------------
    # Goals and paths
    # ------------------------------------------------------------------------------------------

    def _cost(self, goal, args) -> torch.Tensor:
        """``(B,)`` the goal's cost on each copy's beliefs (``torch.func.vmap``, or a loop; :attr:`goal_modes`)."""
        mode = self.goal_modes.get(goal.name)
        if mode != "loop":
            try:
                out = torch.func.vmap(_per_copy(goal.cost, len(args)))(*_flat(args))
                self.goal_modes[goal.name] = "vmap"
                return out
            except Exception:  # noqa: BLE001 - vmap cannot trace this cost: the loop below, or its own error
                if mode == "vmap":
                    raise
                self.goal_modes[goal.name] = "loop"
        return torch.stack([goal.cost(*(Belief(a.mean[b], a.cov[b]) for a in args)).reshape(())
                            for b in range(self.batch)])

    def _available(self, goal, beliefs) -> torch.Tensor:
        if goal.available is None:
            return torch.ones(self.batch, dtype=torch.bool)
        args = [beliefs[k] for k in goal.inputs]
        if self._avail_modes.get(goal.name) != "loop":
            try:
                out = torch.func.vmap(_per_copy(goal.available, len(args)))(*_flat(args))
                self._avail_modes[goal.name] = "vmap"
                return torch.as_tensor(out).to(torch.bool).reshape(self.batch)
            except Exception:  # noqa: BLE001 - a Python bool (data-dependent) cannot be vmapped: loop
                self._avail_modes[goal.name] = "loop"
        return torch.tensor([bool(goal.available(*(Belief(a.mean[b], a.cov[b]) for a in args)))
                             for b in range(self.batch)])

    def _paths(self, beliefs, twins, leaves, avail):
        live = {n for n, t in twins.items() if t.mean.requires_grad or t.cov.requires_grad}
        costs, terms = {}, {}
        for g in self.goals.values():
            cost, store, alive = _goal_term(g, beliefs, twins, live, leaves=True,
                                            evaluate=lambda goal, args: self._cost(goal, args))
            costs[g.name] = cost.detach()
            if bool(avail[g.name].any()):
                terms[g.name] = (torch.where(avail[g.name], cost, 0.0).sum(), store, alive)
        self._check_goals(costs)
        grads = _chain_grads(twins, leaves, terms)
        gradients = []
        for p in self.paths:
            gr = grads.get(p.trace)
            d = self.actions[p.action].dim
            gr = torch.zeros(self.batch, d, dtype=DTYPE) if gr is None else gr.detach()
            gradients.append(torch.where(avail[p.goal][:, None], gr, 0.0))
        _check_finite(self, dict(zip((p.trace for p in self.paths), gradients)))
        return costs, BatchedPathGradients(self.paths, tuple(gradients), tuple(avail[p.goal] for p in self.paths))

    def _check_goals(self, costs) -> None:
        for name, c in costs.items():
            bad = ~torch.isfinite(c)
            if bool(bad.any()):
                raise FloatingPointError(
                    f"goal '{name}' is not finite in copies {bad.nonzero().flatten().tolist()} "
                    f"(values {c[bad].tolist()}): check its cost function on those copies' beliefs (a division by "
                    "a vanishing distance or covariance?); the step was undone (the graph is as before it)"
                )

    # ------------------------------------------------------------------------------------------
    # Input checks
    # ------------------------------------------------------------------------------------------

    def _measurements(self, measurements, present) -> tuple[dict, dict]:
        """``(z, have)``: sensor → ``(B, m)`` readings (missing rows zeroed, so no NaN enters a factor) and
        sensor → ``(B,)`` bool."""
        B = self.batch
        for n in list(measurements) + list(present):
            if n not in self.sensors:
                raise _UnknownNameError(_unknown("a measurement", n, self.sensors, "a sensor"))
        z, have = {}, {}
        for n, sensor in self.sensors.items():
            v = measurements.get(n)
            if v is None:
                z[n] = torch.zeros(B, sensor.dim, dtype=DTYPE)
                have[n] = torch.zeros(B, dtype=torch.bool)
                continue
            t = as_tensor(v, name=f"sensor '{n}'")
            if t.shape != (B, sensor.dim):
                raise GraphError(f"sensor '{n}': expected readings of shape (B, m) = ({B}, {sensor.dim}), one row per "
                                 f"copy (a NaN row where a copy has none), got {tuple(t.shape)}")
            ok = torch.isfinite(t).all(1)
            if n in present:
                p = torch.as_tensor(present[n])
                if p.shape != (B,):
                    raise GraphError(f"present['{n}']: expected a ({B},) bool mask, one flag per copy, "
                                     f"got shape {tuple(p.shape)}")
                ok = ok & p.to(torch.bool)
            z[n] = torch.where(ok[:, None], t, 0.0)
            have[n] = ok
        return z, have

    def _actions(self, actions) -> dict[str, torch.Tensor]:
        B = self.batch
        out = {n: torch.zeros(B, a.dim, dtype=DTYPE) for n, a in self.actions.items()}
        for n, v in actions.items():
            if n not in self.actions:
                raise _UnknownNameError(_unknown("an action value", n, self.actions, "an action"))
            t = as_tensor(v, name=f"action '{n}'").detach()
            if t.shape != (B, self.actions[n].dim):
                raise GraphError(f"action '{n}': expected shape (B, d) = ({B}, {self.actions[n].dim}), one row per "
                                 f"copy, got {tuple(t.shape)}")
            bad = ~torch.isfinite(t).all(1)
            if bool(bad.any()):
                raise GraphError(f"action '{n}' is not finite in copies {bad.nonzero().flatten().tolist()}; refusing "
                                 "to drive the estimators with it")
            out[n] = t
        return out

    def _note(self, name: str, text: str) -> None:
        key = f"{name}:{text.split()[0]}"
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(f"interconnection '{name}': {text}; rejections are counted per copy in "
                          "BatchedGraph.rejections and reported in BatchedStepResult.rejected (this warning is given "
                          "once)", stacklevel=4)

    def _warn(self, rejected) -> None:
        for name, r in rejected.items():
            if bool(r.any()):
                self._note(name, f"rejected a reading (normalised innovation beyond the χ² {self._gated[name]} "
                                 f"quantile) in copies {r.nonzero().flatten().tolist()}")

    def __repr__(self) -> str:
        s = self.structure
        return (f"BatchedGraph(batch={self.batch}, {len(s.estimators)} estimators, {len(s.interconnections)} "
                f"interconnections, {len(self.paths)} paths)")


def _per_copy(fn, k: int):
    """``fn`` over ``k`` beliefs, as a function of their ``2k`` tensors (what ``vmap`` maps over)."""

    def one(*flat):
        out = fn(*(Belief(flat[2 * i], flat[2 * i + 1]) for i in range(k)))
        return torch.as_tensor(out).reshape(())

    return one


def _flat(beliefs) -> list[torch.Tensor]:
    return [t for b in beliefs for t in (b.mean, b.cov)]
