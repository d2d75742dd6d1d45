"""The wiring of an AICON graph: name and dimension checks, update order, dependencies.

:class:`Wiring` is what :meth:`wtfg.Graph.build` validates and the running graph and the
gradient paths read: which interconnections feed which estimator, the estimators' update
order (upstream first, ties and cycles broken by insertion order), which earlier estimators
each update reads and which actions drive it.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from wtfg.belief import DTYPE
from wtfg.components import Action, Goal, RecursiveEstimator, Sensor
from wtfg.interconnection import Interconnection


class GraphError(ValueError):
    """The graph is malformed, or a step was given input that does not fit it; the message lists
    every problem found and how to fix it."""


class _UnknownNameError(GraphError, KeyError):
    """A step named a sensor or action the graph does not have (also a ``KeyError``)."""

    __str__ = Exception.__str__  # no KeyError quoting of the message


@dataclass
class Wiring:
    """The validated wiring of a graph (names, kinds, update order, dependencies)."""

    sensors: dict[str, Sensor]
    estimators: dict[str, RecursiveEstimator]
    interconnections: dict[str, Interconnection]
    actions: dict[str, Action]
    goals: dict[str, Goal]
    order: tuple[str, ...] = ()
    feeds: dict[str, list[tuple[Interconnection, int]]] = field(default_factory=dict)
    depends: dict[str, tuple[str, ...]] = field(default_factory=dict)
    drives: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @classmethod
    def resolve(cls, graph) -> Wiring:
        s = cls(
            graph.of_kind(Sensor), graph.of_kind(RecursiveEstimator), graph.of_kind(Interconnection),
            graph.of_kind(Action), graph.of_kind(Goal),
        )
        problems = s._check_names()
        if problems:
            raise GraphError(_report(problems))
        problems += s._check_dimensions()
        s._wire()
        problems += s._check_reach()
        if problems:
            raise GraphError(_report(problems))
        return s

    def dim(self, name: str) -> int:
        for table in (self.sensors, self.estimators, self.actions):
            if name in table:
                return table[name].dim
        raise KeyError(name)

    def _check_names(self) -> list[str]:
        problems = []
        quantities = {**self.sensors, **self.estimators, **self.actions}
        for ic in self.interconnections.values():
            for n in ic.inputs:
                if n not in quantities:
                    problems.append(_unknown(f"interconnection '{ic.name}'", n, quantities, "an input"))
            ests = [n for n in ic.inputs if n in self.estimators]
            if not ests:
                problems.append(
                    f"interconnection '{ic.name}' connects no estimator (inputs {list(ic.inputs)}): "
                    "an interconnection must feed at least one recursive estimator"
                )
            for n in ic.updates or ():
                if n not in ests:
                    problems.append(
                        f"interconnection '{ic.name}' updates '{n}', which is not one of its estimator "
                        f"inputs {ests}"
                    )
            if ic.updates is not None and not ic.updates:
                problems.append(f"interconnection '{ic.name}' updates no estimator (updates=())")
        for e in self.estimators.values():
            for a in e.process.controls:
                if a not in self.actions:
                    problems.append(_unknown(f"estimator '{e.name}' process model", a, self.actions, "a control"))
        for g in self.goals.values():
            if not g.inputs:
                problems.append(f"goal '{g.name}' reads no estimator: give it inputs")
            for n in g.inputs:
                if n not in self.estimators:
                    problems.append(_unknown(f"goal '{g.name}'", n, self.estimators, "an input estimator"))
        return problems

    def _check_dimensions(self) -> list[str]:
        problems = []
        for ic in self.interconnections.values():
            dims = {n: self.dim(n) for n in ic.inputs}
            zeros = [torch.zeros(1, d, dtype=DTYPE) for d in dims.values()]
            where = f"interconnection '{ic.name}' ({type(ic).__name__}) with input dims {dims}"
            try:
                with torch.no_grad():
                    r = ic.residual(*zeros)
                if tuple(r.shape) != (1, ic.dim):  # before the Jacobians, which would fail obscurely
                    problems.append(f"{where} returns a residual of shape {tuple(r.shape)}, expected (1, {ic.dim})")
                    continue
                with torch.no_grad():
                    jac = ic.jacobians(*zeros)
                    R = ic.noise_cov(*zeros)
            except Exception as err:  # noqa: BLE001 - reported with context
                problems.append(f"{where} fails on zero inputs: {type(err).__name__}: {err}")
                continue
            for n, J in zip(ic.inputs, jac):
                if tuple(J.shape) != (1, ic.dim, dims[n]):
                    problems.append(
                        f"{where}: Jacobian w.r.t. '{n}' has shape {tuple(J.shape)}, expected (1, {ic.dim}, {dims[n]})"
                    )
            if R.shape[-2:] != (ic.dim, ic.dim):
                problems.append(f"{where}: noise covariance has shape {tuple(R.shape)}, expected ({ic.dim}, {ic.dim})")
        for e in self.estimators.values():
            u = [torch.zeros(1, self.actions[a].dim, dtype=DTYPE) for a in e.process.controls]
            where = f"estimator '{e.name}' (dim {e.dim}) process model {type(e.process).__name__}"
            try:
                with torch.no_grad():
                    x = e.process.predict(e.prior.mean.unsqueeze(0), *u)
            except Exception as err:  # noqa: BLE001
                problems.append(f"{where} fails: {type(err).__name__}: {err}")
                continue
            if tuple(x.shape) != (1, e.dim):
                problems.append(f"{where} returns shape {tuple(x.shape)}, expected (1, {e.dim})")
        for g in self.goals.values():
            try:
                c = g.cost(*(self.estimators[n].prior for n in g.inputs))
            except Exception as err:  # noqa: BLE001
                problems.append(f"goal '{g.name}' fails on its inputs' priors: {type(err).__name__}: {err}")
                continue
            if not isinstance(c, torch.Tensor) or c.numel() != 1:
                problems.append(f"goal '{g.name}' must return a scalar tensor, got {type(c).__name__}")
        for s in self.sensors.values():
            if not any(s.name in ic.inputs for ic in self.interconnections.values()):
                warnings.warn(f"sensor '{s.name}' feeds no interconnection; its measurements are unused", stacklevel=4)
        return problems

    def _wire(self) -> None:
        names = list(self.estimators)
        self.feeds = {n: [] for n in names}
        for ic in self.interconnections.values():
            ests = [n for n in ic.inputs if n in self.estimators]
            for n in ic.updates if ic.updates is not None else ests:
                self.feeds[n].append((ic, ic.inputs.index(n)))
        reads = {
            n: {k for ic, _ in self.feeds[n] for k in ic.inputs if k in self.estimators and k != n} for n in names
        }
        self.order = _order(names, reads)
        rank = {n: i for i, n in enumerate(self.order)}
        self.depends = {n: tuple(k for k in self.order if k in reads[n] and rank[k] < rank[n]) for n in names}
        self.drives = {}
        for n in names:
            acts = list(self.estimators[n].process.controls)
            acts += [a for ic, _ in self.feeds[n] for a in ic.inputs if a in self.actions and a not in acts]
            self.drives[n] = tuple(acts)

    def _check_reach(self) -> list[str]:
        from wtfg.paths import enumerate_paths

        paths = enumerate_paths(self)
        problems = []
        for g in self.goals:
            if not any(p.goal == g for p in paths):
                problems.append(
                    f"goal '{g}' reaches no action: no chain of estimators from its inputs "
                    f"{list(self.goals[g].inputs)} leads to an estimator driven by an action (through its "
                    "process model or an interconnection that reads the action)"
                )
        for a in self.actions if self.goals else ():  # no goals at all: an estimation-only graph
            if not any(p.action == a for p in paths):
                problems.append(
                    f"action '{a}' is reached by no goal: drive an estimator with it (process model "
                    "controls) and give a goal that reads that estimator or one downstream of it"
                )
        return problems


def _order(names: list[str], reads: dict[str, set[str]]) -> tuple[str, ...]:
    """Topological order of the estimators (k before i when i reads k), ties and cycles broken
    by insertion order, so appending a downstream estimator leaves the others in place."""
    index = {n: i for i, n in enumerate(names)}
    remaining, order = list(names), []
    while remaining:
        ready = [n for n in remaining if not (reads[n] & set(remaining))]
        pick = min(ready or remaining, key=index.__getitem__)
        order.append(pick)
        remaining.remove(pick)
    return tuple(order)


def _unknown(where: str, name: str, known: Mapping, what: str) -> str:
    import difflib

    close = difflib.get_close_matches(name, list(known), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else f" (known: {sorted(known)})"
    return f"{where} names '{name}' as {what}, but the graph has no such component{hint}"


def _report(problems: list[str]) -> str:
    return "the graph is not valid:\n  - " + "\n  - ".join(problems)
