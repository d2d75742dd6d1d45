"""The :class:`Graph` builder and the built, running :class:`AiconGraph`.

A graph is built from components (:class:`Sensor`, :class:`RecursiveEstimator`,
:class:`Interconnection`, :class:`Action`, :class:`Goal`). Adding a component never modifies an
existing one: the update order of the existing estimators and the gradient paths that do not
pass through the new component stay as they were, the path set only grows.

One control step (:meth:`AiconGraph.step`): the estimators update in order on GTSAM, each with
the evidence of its incident interconnections whose inputs are available and whose readings
pass their innovation gate; then the torch twin of every update that lies on a gradient path is
evaluated and the per-path gradients ``∇ᵖ_a g_k`` are chained (:mod:`wtfg.paths`). A step is all
or nothing: if any part fails, the graph is left as it was before it.

**Innovation gating.** An interconnection that reads a sensor (not an ``exact`` one) checks each
reading before it enters the update: its normalised innovation ``ε = rᵀ S⁻¹ r`` — the residual
``r`` at the predicted mean, ``S = H P⁻ Hᵀ + R`` with the predicted covariance ``P⁻`` and the
folded noise ``R`` — against the ``gate`` quantile of ``χ²(m)`` (0.999 by default). A reading
beyond it is skipped, counted (:attr:`AiconGraph.rejections`), reported in the step's
``StepResult.rejected`` (and the run log's ``/diagnostics``) and warned about once per
interconnection. Two rules keep the gate from starving an estimator that is far off: ``P⁻``
includes the prior, so an estimator that starts broad accepts what it has not yet learnt; and
after :data:`REACQUIRE` consecutive rejections an interconnection's next reading is accepted
(with a warning), as a tracker re-acquires a lost target.

**Re-used estimates.** An interconnection folds the other inputs' uncertainty as independent at
every step (AICON's fold). Estimators built with ``cross_covariances=True`` keep their joint error
covariance instead and fold each other by the consider update (:mod:`wtfg.correlations`).
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from wtfg.belief import Belief, as_tensor
from wtfg.components import Action, Goal, RecursiveEstimator, Sensor
from wtfg.correlations import CrossCovariances
from wtfg.estimation import BoundFactor, GtsamEstimator
from wtfg.interconnection import Interconnection
from wtfg.surrogate import TwinFactor, action_leaves, correct, linearize, predict
from wtfg.wiring import GraphError, Wiring, _unknown, _UnknownNameError

_KINDS = (Sensor, RecursiveEstimator, Interconnection, Action, Goal)
REACQUIRE = 5
"""Consecutive rejected readings of one interconnection after which its next reading is accepted."""


class Graph:
    """Builder of an AICON graph.

    Example:
        >>> from wtfg.factors import Velocity
        >>> world = Graph().add(
        ...     Action("v", 2),
        ...     RecursiveEstimator("x", 2, ([0, 0], [1, 1]), Velocity("v", 0.1), process_noise=1e-3),
        ...     Goal("home", ("x",), lambda x: (x.mean ** 2).sum()),
        ... ).build()
        >>> [str(p) for p in world.paths]
        ['home → x → v']
    """

    def __init__(self):
        self._components: dict[str, object] = {}

    def add(self, *components) -> Graph:
        """Add components (any kind). Names are unique across the whole graph."""
        for c in components:
            if not isinstance(c, _KINDS):
                raise GraphError(
                    f"cannot add {c!r}: a graph holds Sensor, RecursiveEstimator, Interconnection, "
                    "Action and Goal objects"
                )
            if not isinstance(getattr(c, "name", None), str) or not c.name:
                raise GraphError(f"{type(c).__name__} {c!r} needs a non-empty string name")
            if c.name in self._components:
                raise GraphError(
                    f"duplicate name '{c.name}': a {type(self._components[c.name]).__name__} already has it; "
                    "names are unique across sensors, estimators, interconnections, actions and goals"
                )
            self._components[c.name] = c
        return self

    def __contains__(self, name: str) -> bool:
        return name in self._components

    def __getitem__(self, name: str):
        return self._components[name]

    def of_kind(self, kind) -> dict[str, object]:
        return {n: c for n, c in self._components.items() if isinstance(c, kind)}

    def build(self, backend: str = "gtsam", *, batch: int | None = None):
        """Validate and build the running graph (raises :class:`GraphError`).

        ``backend="gtsam"`` (the default and the reference): an :class:`AiconGraph`, one copy on GTSAM.
        ``backend="torch"``: a :class:`wtfg.BatchedGraph` of ``batch`` copies stepped together in torch.
        """
        if backend == "gtsam":
            if batch is not None:
                raise ValueError("batch is for backend='torch' (B copies in torch); the GTSAM backend runs one copy")
            return AiconGraph(Wiring.resolve(self))
        if backend == "torch":
            from wtfg.batched import BatchedGraph

            if batch is None:
                raise ValueError("backend='torch' needs batch=B, the number of copies to step together")
            return BatchedGraph(Wiring.resolve(self), batch=batch)
        raise ValueError(f"unknown backend {backend!r}: choose 'gtsam' (one copy, the reference) or 'torch' "
                         "(batch=B copies)")


@dataclass(frozen=True)
class StepResult:
    """What one control step produced.

    Attributes:
        step: step index (1 after the first step).
        beliefs: belief of every estimator after this step.
        goal_costs: cost of every goal on the beliefs.
        goal_available: availability of every goal on the beliefs (an unavailable goal's
            paths carry zero gradients).
        paths: the per-path gradients w.r.t. the actions applied in this step (``None`` when
            gradients were not requested).
        relinearized: the estimators whose smoother relinearised an earlier state in this step
            (their paths differentiate the filter step, not the re-solve; see
            ``RecursiveEstimator.lag``).
        rejected: the interconnections whose reading failed its innovation gate this step.
    """

    step: int
    beliefs: dict[str, Belief]
    goal_costs: dict[str, float]
    goal_available: dict[str, bool]
    paths: object | None
    relinearized: tuple[str, ...] = ()
    rejected: tuple[str, ...] = ()


class AiconGraph:
    """A built AICON graph: GTSAM estimators, the torch twin and the gradient paths."""

    def __init__(self, structure: Wiring):
        from wtfg.paths import enumerate_paths

        self.structure = structure
        self.order = structure.order
        self.estimators = {n: GtsamEstimator(structure.estimators[n]) for n in self.order}
        self.paths = enumerate_paths(structure)
        self._on_path = {n for p in self.paths for n in p.trace[1:-1]}
        self._gated = gated_interconnections(structure)
        tracked = {n: e.dim for n, e in structure.estimators.items() if e.cross_covariances}
        self.correlations = CrossCovariances(tracked) if tracked else None
        """The cross-covariance ledger of the estimators that track theirs (:mod:`wtfg.correlations`), or ``None``."""
        self.reset()

    @property
    def sensors(self) -> dict[str, Sensor]:
        return self.structure.sensors

    @property
    def actions(self) -> dict[str, Action]:
        return self.structure.actions

    @property
    def goals(self) -> dict[str, Goal]:
        return self.structure.goals

    def reset(self, priors: Mapping[str, Belief] | None = None) -> None:
        """Restart every estimator from its prior (or the given ones)."""
        priors = priors or {}
        for n, e in self.estimators.items():
            e.reset(priors.get(n))
        if self.correlations is not None:
            self.correlations.reset({n: self.estimators[n].belief.cov for n in self.correlations.names})
        self.step_count = 0
        self._last = None
        self.rejections: dict[str, int] = dict.fromkeys(self._gated, 0)
        """Readings each gated interconnection has rejected since the last reset."""
        self.rejected_innovations: tuple[RejectedInnovation, ...] = ()
        """The readings the gate rejected in the last step, with their innovations."""
        self._in_row: dict[str, int] = dict.fromkeys(self._gated, 0)
        self._warned: set[str] = set()

    @property
    def beliefs(self) -> dict[str, Belief]:
        return {n: e.belief for n, e in self.estimators.items()}

    @property
    def last_measurements(self) -> dict[str, torch.Tensor] | None:
        """The validated measurements of the last step (sensor name → tensor; missing ones absent), or
        ``None`` before the first step after a reset."""
        return None if getattr(self, "_last", None) is None else dict(self._last[1])

    def step(
        self,
        measurements: Mapping[str, object],
        actions: Mapping[str, object] | None = None,
        *,
        gradients: bool = True,
    ) -> StepResult:
        """Run one control step.

        Args:
            measurements: sensor name -> ``(dim,)`` value; an absent or ``None`` entry is a
                missing measurement (its interconnections are skipped this step). A NaN or
                infinite measurement is rejected with a warning and treated as missing.
            actions: action name -> ``(dim,)`` value applied since the previous step (absent
                actions are zero).
            gradients: compute the gradient paths (turn off for pure estimation).
        """
        z = self._measurements(measurements)
        u = self._actions(actions or {})
        records, last, count, gate = {}, self._last, self.step_count, _GateLog(dict(self._in_row))
        joint = None if self.correlations is None else self.correlations.snapshot()
        fused = gradients and bool(self.paths)  # the twin is built inside each update, the goals evaluated once
        try:
            for n in self.order:
                records[n] = self._update(n, z, u, gate, records if fused else None)
            self._last = (records, z, u)
            self.step_count += 1
            beliefs = self.beliefs
            paths = None
            if fused:
                from wtfg.paths import chain, goal_terms

                terms, costs, avail = goal_terms(self, records, beliefs)
                self._check_goals(costs, records, z)
                paths = chain(self, records, terms, avail)
            else:
                costs, avail = self._goal_values(beliefs, records, z)
        except Exception:
            for n, r in records.items():  # all or nothing: the estimators already updated go back
                self.estimators[n].restore(r.prior)
            if joint is not None:
                self.correlations.restore(joint)
            self._last, self.step_count = last, count
            raise
        self._in_row = gate.in_row
        self.rejected_innovations = tuple(gate.innovations)
        for name in gate.rejected:
            self.rejections[name] += 1
        self._warn(gate)
        relinearized = tuple(n for n in self.order if self.estimators[n].relinearized)
        return StepResult(self.step_count, beliefs, costs, avail, paths, relinearized, tuple(gate.rejected))

    def _goal_values(self, beliefs: Mapping[str, Belief], records=None, z=None):
        costs, avail = {}, {}
        with torch.no_grad():
            for g in self.goals.values():
                args = [beliefs[n] for n in g.inputs]
                avail[g.name] = True if g.available is None else bool(g.available(*args))
                costs[g.name] = float(g.cost(*args))
        self._check_goals(costs, records, z)
        return costs, avail

    def _check_goals(self, costs: dict[str, float], records=None, z=None) -> None:
        for name, cost in costs.items():
            if not math.isfinite(cost):
                raise FloatingPointError(
                    f"goal '{name}' evaluated to {cost} at step {self.step_count}"
                    f"{self._blame(self.goals[name], records, z)}; the step was undone (the graph is as before it)"
                )

    def _blame(self, goal: Goal, records, z) -> str:
        """Where a goal's non-finite value comes from: its inputs' beliefs and the readings that fed them."""
        if records is None:
            return ": check its cost function on these beliefs (a division by a vanishing distance or covariance?)"
        beliefs = {n: self.estimators[n].belief for n in goal.inputs}
        big = [n for n, b in beliefs.items()
               if not bool(torch.isfinite(b.mean).all()) or float(b.mean.abs().max()) > 1e100]
        if not big:
            return ": check its cost function on these beliefs (a division by a vanishing distance or covariance?)"
        readings = {k: z[k][0].tolist() for n in big for ic, _ in records[n].used for k in ic.inputs if k in z}
        return (f" on the beliefs of {big} (means {[beliefs[n].mean.tolist() for n in big]}), updated this step with "
                f"readings {readings}: check those readings (an outlier past the innovation gate, or an ungated "
                "interconnection?)")

    def total_gradients(self) -> dict[tuple[str, str], torch.Tensor]:
        """Full autograd gradient of every goal w.r.t. every action, for the last step.

        The reference that a goal's path gradients sum to (``PathGradients.goal_total``).
        """
        from wtfg.paths import total_gradients

        if getattr(self, "_last", None) is None:
            raise RuntimeError("total_gradients() needs a step first: call step()")
        records, _, u = self._last
        _, avail = self._goal_values(self.beliefs)
        return total_gradients(self, records, u, avail)

    def _update(self, name: str, z: dict, u: dict, gate: _GateLog, twins: dict | None):
        """One estimator's update. With ``twins`` (the records of the estimators already updated this
        step) and ``name`` on a gradient path, its torch twin is built from the same linearisation:
        the actions driving it and the live estimates it reads enter as leaves (kept in the record)."""
        est = self.estimators[name]
        spec, prior = est.spec, est.belief
        feeds = [(ic, slot) for ic, slot in self.structure.feeds[name]
                 if not any(n in self.sensors and n not in z for n in ic.inputs)]
        twin = twins is not None and name in self._on_path
        ledger = self.correlations if self.correlations is not None and name in self.correlations else None
        with torch.set_grad_enabled(twin):
            act, leaves = action_leaves(u, self.structure.drives[name]) if twin else (u, {})
            controls = [act[a] for a in spec.process.controls]
            gated = any(ic.name in self._gated for ic, _ in feeds)
            if ledger is None:
                mean_pred, cov_pred = predict(spec, prior, controls, cov=twin or gated)
            else:
                mean_pred, cov_pred, F = predict(spec, prior, controls, jacobian=True)
                ledger.predict(name, F, cov_pred)
            x_lin = mean_pred.unsqueeze(0)  # GTSAM's first linearisation point, the gate's and the twin's
            bound, used, linearized, considered = [], [], [], []
            for ic, slot in feeds:
                factor = TwinFactor(ic, slot, *self._inputs(ic, z, act, twins if twin else None, leaves))
                if ledger is None:
                    r, H, R = linearize(factor, x_lin)
                    H_used, R_used, frozen = H, R, False
                else:
                    r, H, R, jac = linearize(factor, x_lin, every_input=True)
                    at = tuple(x_lin if k == slot else v for k, v in enumerate(factor.values))
                    folded = ledger.consider(name, ic, slot, at, jac, H, R, factor.covs)
                    H_used, R_used, R_rest = (H, R, R) if folded is None else folded
                    frozen = folded is not None
                if ic.name in self._gated and not gate.admit(ic, r.detach(), H_used.detach(), cov_pred.detach(),
                                                             R_used.detach(), self._gated[ic.name], name):
                    continue
                values = tuple(x_lin.detach() if k == slot else v.detach() for k, v in enumerate(factor.values))
                bound.append(BoundFactor(ic, slot, values, R_used.detach(), (r.detach()[None], H_used.detach()[None]),
                                         frozen=frozen))
                used.append((ic, slot))
                linearized.append((r, H_used, R_used))
                if ledger is not None:
                    considered.append((ic, slot, jac, H_used, R_used, R_rest, H))
            posterior = est.update([c.detach() for c in controls], bound, predicted=mean_pred.detach())
            if ledger is not None:
                ledger.update(name, posterior.cov, considered)
            belief = correct(mean_pred, cov_pred, linearized) if twin else None
        return _Record(prior, tuple(used), belief, leaves)

    def _warn(self, gate: _GateLog) -> None:
        for name, text in gate.notes.items():
            if name not in self._warned or text.startswith("accepted"):
                self._warned.add(name)
                ic = self.structure.interconnections[name]
                sensors = [n for n in ic.inputs if n in self.sensors]
                warnings.warn(f"interconnection '{name}' (sensor {', '.join(sensors)}) at step {self.step_count}: "
                              f"{text}; rejections are counted in graph.rejections, reported in "
                              "StepResult.rejected and logged at /diagnostics (this warning is given once)",
                              stacklevel=4)

    def _inputs(self, ic: Interconnection, z: dict, u: dict, twins: dict | None = None, leaves: dict | None = None):
        """``(values, covs)`` of ``ic``'s inputs: readings, actions and current beliefs. With ``twins``, an
        estimate whose twin was built this step enters as a leaf belief (added to ``leaves``)."""
        values, covs = [], []
        for n in ic.inputs:
            if n in self.sensors:
                values.append(z[n])
                covs.append(self.sensors[n].cov)
            elif n in self.actions:
                values.append(u[n].unsqueeze(0))
                covs.append(None)
            else:
                b = self.estimators[n].belief
                if twins is not None and n in twins and twins[n].twin is not None:
                    if n not in leaves:
                        leaves[n] = Belief(b.mean.detach().requires_grad_(True), b.cov.detach().requires_grad_(True))
                    b = leaves[n]
                values.append(b.mean.unsqueeze(0))
                covs.append(b.cov)
        return values, covs

    def _measurements(self, measurements: Mapping[str, object]) -> dict[str, torch.Tensor]:
        out = {}
        for n, v in measurements.items():
            if n not in self.sensors:
                raise _UnknownNameError(_unknown("a measurement", n, self.sensors, "a sensor"))
            if v is None:
                continue
            t = as_tensor(v, name=f"sensor '{n}'").reshape(-1)
            if t.numel() != self.sensors[n].dim:
                raise GraphError(f"sensor '{n}' expects {self.sensors[n].dim} values, got {t.numel()}")
            if not np.isfinite(t.detach().numpy()).all():
                warnings.warn(
                    f"sensor '{n}': measurement {t.numpy()} is not finite; rejected (treated as missing)",
                    stacklevel=3,
                )
                continue
            out[n] = t.unsqueeze(0)
        return out

    def _actions(self, actions: Mapping[str, object]) -> dict[str, torch.Tensor]:
        out = {n: a.zero() for n, a in self.actions.items()}
        for n, v in actions.items():
            if n not in self.actions:
                raise _UnknownNameError(_unknown("an action value", n, self.actions, "an action"))
            t = as_tensor(v, name=f"action '{n}'").reshape(-1).detach()
            if t.numel() != self.actions[n].dim:
                raise GraphError(f"action '{n}' expects {self.actions[n].dim} values, got {t.numel()}")
            if not np.isfinite(t.numpy()).all():
                raise GraphError(f"action '{n}' is not finite: {t.numpy()}; refusing to drive the estimators with it")
            out[n] = t
        return out

    def __repr__(self) -> str:
        s = self.structure
        return (
            f"AiconGraph({len(s.estimators)} estimators, {len(s.interconnections)} interconnections, "
            f"{len(s.sensors)} sensors, {len(s.actions)} actions, {len(s.goals)} goals, {len(self.paths)} paths)"
        )


@dataclass(frozen=True)
class _Record:
    """One estimator update: what the twin needs to replay it and, in a step with gradients, the twin itself."""

    prior: Belief
    used: tuple[tuple[Interconnection, int], ...]
    twin: Belief | None = None
    """The twin's updated belief (carrying the autograd graph), built in the update when it lies on a path."""
    leaves: dict | None = None
    """The twin's leaves: action name → tensor, estimator name → :class:`Belief` (values of its belief)."""


@dataclass(frozen=True)
class RejectedInnovation:
    """A reading the innovation gate rejected: its innovation on the predicted belief (the
    estimate did not take it). A consistency check counts it with the accepted ones: the NIS of
    a consistent filter is χ² over every reading, the gated-out tail included."""

    estimator: str
    interconnection: str
    innovation: np.ndarray
    """``(m,)`` ``ν = -h(x⁻, v)``."""
    S: np.ndarray
    """``(m, m)`` ``H P⁻ Hᵀ + R``, the covariance the gate judged it against."""
    nis: float


class _GateLog:
    """One step's innovation-gate decisions (committed to the graph only if the step succeeds)."""

    def __init__(self, in_row: dict[str, int]):
        self.in_row = in_row
        self.innovations: list[RejectedInnovation] = []
        self.notes: dict[str, str] = {}

    @property
    def rejected(self) -> list[str]:
        """The interconnections whose reading was rejected, in order."""
        return [i.interconnection for i in self.innovations]

    def admit(self, ic: Interconnection, r: torch.Tensor, H: torch.Tensor, cov_pred: torch.Tensor,
              noise: torch.Tensor, probability: float, estimator: str = "") -> bool:
        """Whether the reading passes the gate (or is accepted to re-acquire after :data:`REACQUIRE` rejections).

        A non-finite residual or Jacobian is not an outlier but a broken factor: it is admitted, and
        the estimator's update raises the error that names it.
        """
        r, H = r.numpy(), H.numpy()  # tiny matrices: numpy is several times cheaper than torch here
        if not (np.isfinite(r).all() and np.isfinite(H).all()):
            return True
        S = H @ cov_pred.numpy() @ H.T + noise.numpy()
        try:
            nis = float(r @ np.linalg.solve(S, r))
        except np.linalg.LinAlgError:  # a singular innovation covariance: nothing to gate against
            return True
        limit = chi2_quantile(probability, ic.dim)
        reject, reacquire, in_row = gate_rule(np.array([nis]), np.array([True]), limit,
                                              np.array([self.in_row[ic.name]]))
        if reacquire[0]:
            self.notes[ic.name] = (f"accepted a reading after {self.in_row[ic.name]} rejected in a row (normalised "
                                   f"innovation {nis:.3g}), to re-acquire")
        self.in_row[ic.name] = int(in_row[0])
        if not reject[0]:
            return True
        self.innovations.append(RejectedInnovation(estimator, ic.name, -r, S, nis))
        self.notes.setdefault(ic.name, f"rejected a reading: normalised innovation {nis:.3g} > "
                                       f"χ²({ic.dim}) {probability} quantile {limit:.3g}")
        return False


def gate_rule(nis: np.ndarray, judged: np.ndarray, limit: float, in_row: np.ndarray):
    """The innovation gate's decision, elementwise over readings (one per graph copy).

    A judged reading (finite residual and Jacobian, regular ``S``) passes when its normalised
    innovation is finite and at most ``limit``; one that fails is rejected, unless :data:`REACQUIRE`
    readings in a row were rejected before it, when it is accepted to re-acquire. An accepted reading
    resets the count, a rejected one adds one; a reading not judged leaves it as it is.

    Args:
        nis: ``(B,)`` normalised innovations; judged: ``(B,)`` bool; in_row: ``(B,)`` rejections in a row.

    Returns:
        ``(reject, reacquire, in_row)``: ``(B,)`` bool, ``(B,)`` bool and the updated counts.
    """
    passes = np.isfinite(nis) & (nis <= limit)
    fail = judged & ~passes
    reacquire = fail & (in_row >= REACQUIRE)
    reject = fail & ~reacquire
    return reject, reacquire, np.where(judged & ~reject, 0, in_row + reject)


def gated_interconnections(structure: Wiring) -> dict[str, float]:
    """Interconnection name → its gate probability, for those that gate: a gate set and a (non-exact) sensor read."""
    return {ic.name: ic.gate for ic in structure.interconnections.values()
            if ic.gate is not None and any(n in structure.sensors and not structure.sensors[n].exact
                                           for n in ic.inputs)}


@functools.cache
def chi2_quantile(probability: float, dof: int) -> float:
    """The ``probability`` quantile of ``χ²(dof)``."""
    from scipy.stats import chi2

    return float(chi2.ppf(probability, dof))
