"""Check a graph's gradient paths against finite differences through the GTSAM estimators.

A goal's path gradients into an action sum to the derivative of the goal's cost after a step
w.r.t. the action applied in that step (:meth:`wtfg.paths.PathGradients.goal_total`). This module
measures that derivative independently: the whole step sequence is re-run on GTSAM from
``reset()`` with only the last step's action perturbed, one component at a time, and a central
difference is taken of the reported goal cost. Use it on your own graph after writing a factor:

>>> rows = check_paths(graph, measurements, actions)            # doctest: +SKIP
>>> max(r.error for r in rows) < 1e-4                           # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GradientCheck:
    """One goal and action: the path gradients' sum, the finite difference, their relative error."""

    goal: str
    action: str
    paths: np.ndarray
    finite_difference: np.ndarray
    error: float
    """``‖paths − fd‖ / max(‖paths‖, ‖fd‖, atol)``: relative, and absolute for gradients below ``atol``
    (whose finite differences are mostly round-off)."""


def replay(graph, measurements: Sequence[Mapping], actions: Sequence[Mapping], *, gradients: bool = False,
           last_actions: Mapping | None = None):
    """Run ``graph`` from ``reset()`` through the steps; returns the last :class:`~wtfg.graph.StepResult`.

    ``last_actions`` replaces the last step's actions; ``gradients`` is asked of the last step only.
    """
    if len(measurements) != len(actions) or not measurements:
        raise ValueError(f"need one actions dict per measurements dict (at least one step); got "
                         f"{len(measurements)} and {len(actions)}")
    graph.reset()
    result = None
    for k, (z, u) in enumerate(zip(measurements, actions)):
        last = k == len(measurements) - 1
        result = graph.step(z, last_actions if last and last_actions is not None else u, gradients=gradients and last)
    return result


def finite_differences(graph, measurements, actions, *, eps: float = 1e-5) -> dict[tuple[str, str], np.ndarray]:
    """``{(goal, action): (d_a,)}`` central differences of each goal's cost w.r.t. the last step's actions."""
    base = {n: np.asarray(v, dtype=float).reshape(-1) for n, v in actions[-1].items()}
    for n, a in graph.actions.items():
        base.setdefault(n, np.zeros(a.dim))
    out = {}
    for n, a in graph.actions.items():
        cols = {g: np.zeros(a.dim) for g in graph.goals}
        for i in range(a.dim):
            costs = []
            for sign in (1.0, -1.0):
                u = {k: v.copy() for k, v in base.items()}
                u[n][i] += sign * eps
                costs.append(replay(graph, measurements, actions, last_actions=u).goal_costs)
            for g in graph.goals:
                cols[g][i] = (costs[0][g] - costs[1][g]) / (2 * eps)
        for g in graph.goals:
            out[(g, n)] = cols[g]
    return out


def check_paths(graph, measurements, actions, *, eps: float = 1e-5, atol: float = 1e-8) -> list[GradientCheck]:
    """Every connected (goal, action) of ``graph``: path-gradient sum vs finite differences (module docstring)."""
    result = replay(graph, measurements, actions, gradients=True)
    if result.paths is None:
        raise ValueError("the graph has no gradient paths to check")
    fd = finite_differences(graph, measurements, actions, eps=eps)
    rows = []
    connected = {(p.goal, p.action) for p in graph.paths}
    for goal, action in sorted(connected):
        if not result.goal_available[goal]:
            continue
        a = result.paths.goal_total(goal, action).numpy()
        f = fd[(goal, action)]
        scale = max(float(np.linalg.norm(a)), float(np.linalg.norm(f)), atol)
        err = float(np.linalg.norm(a - f)) / scale
        rows.append(GradientCheck(goal, action, a, f, err))
    return rows


def recorded_steps(rollout) -> tuple[list[dict], list[dict]]:
    """``(measurements, actions)`` of every step of a :class:`wtfg.loop.Rollout` (to replay it)."""
    return ([dict(f.measurements) for f in rollout.frames],
            [{n: np.asarray(v, dtype=float) for n, v in f.actions.items()} for f in rollout.frames])


def as_table(rows: Sequence[GradientCheck]) -> str:
    """The rows as a plain-text table (goal, action, ‖paths‖, relative error)."""
    lines = [f"{'goal':<24} {'action':<16} {'|paths|':>10} {'rel. error':>10}"]
    lines += [f"{r.goal:<24} {r.action:<16} {np.linalg.norm(r.paths):>10.3e} {r.error:>10.2e}" for r in rows]
    return "\n".join(lines)
