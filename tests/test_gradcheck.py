"""Path gradients are the derivative of GTSAM's estimate: central differences through the estimators.

Each check re-runs the whole step sequence on GTSAM from ``reset()`` with only the last action
perturbed (:mod:`wtfg.gradcheck`) and compares the goal's path-gradient sum with it: to 1e-4
relative on nonlinear graphs, 1e-8 on linear ones. Every interconnection and process model of
``wtfg.factors`` gets a small graph of its own (the factor's first input the estimator it updates,
its second an upstream estimator with an action of its own, the rest sensors); the three task
graphs are checked on recorded closed-loop steps.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from test_factors import IC_CASES, _inputs
from test_gating import _tour
from wtfg.factors import DirectMeasurement, Displacement, PlanarOdometry, Velocity

from wtfg import Action, Goal, Graph, RecursiveEstimator, Sensor
from wtfg.gradcheck import check_paths, recorded_steps, replay
from wtfg.interconnection import GATE, Interconnection

NONLINEAR, LINEAR = 1e-4, 1e-8


def _cost(*beliefs):
    """A goal that reads both the means and the covariances."""
    return sum(0.5 * (b.mean ** 2).sum() + torch.trace(b.cov) for b in beliefs)


def _tour_graph():
    """The README tour graph, with a second goal on the target's covariance."""
    return _tour(GATE, Goal("know", ("target",), lambda t: torch.trace(t.cov)))


def _tour_steps(n: int):
    rng = np.random.default_rng(0)
    return ([{"gps": [0.01 * k, 0.0], "sighting": [1.2 + 0.01 * k, 0.3]} for k in range(n)],
            [{"velocity": rng.uniform(-1, 1, 2)} for _ in range(n)])


def _assert_rows(rows, tol):
    assert rows, "no connected goal and action was checked"
    worst = max(rows, key=lambda r: r.error)
    assert worst.error < tol, (f"{worst.goal} → {worst.action}: paths {worst.paths}, finite differences "
                               f"{worst.finite_difference}, relative error {worst.error:.2e}")


@pytest.mark.parametrize("steps", [1, 5])
def test_tour_graph_paths_are_the_derivative_of_the_estimate(steps):
    # at the first sighting the twin used to be linearised at the posterior: 38 % and 144 % off
    _assert_rows(check_paths(_tour_graph(), *_tour_steps(steps)), NONLINEAR)


def test_twin_reproduces_gtsam_s_reported_beliefs_on_a_nonlinear_graph():
    from wtfg.paths import total_gradients

    g = _tour_graph()
    z, u = _tour_steps(1)
    res = replay(g, z, u, gradients=True)
    assert res.paths is not None
    records, zs, us = g._last
    # the total-gradient pass evaluates the same twin; its goal cost on the twin equals GTSAM's
    totals = total_gradients(g, records, us, res.goal_available)
    assert set(totals) == {("reach", "velocity"), ("know", "velocity")}
    from wtfg.surrogate import TwinFactor, twin_update

    spec = g.structure.estimators["target"]
    robot = res.beliefs["robot"]
    tf = TwinFactor(g.structure.interconnections["seen"], 0, (None, robot.mean.unsqueeze(0), zs["sighting"]),
                    (None, robot.cov, g.sensors["sighting"].cov))
    tw = twin_update(spec, records["target"].prior, [], [tf])
    assert torch.allclose(tw.mean, res.beliefs["target"].mean, atol=1e-7), (tw.mean, res.beliefs["target"].mean)
    assert torch.allclose(tw.cov, res.beliefs["target"].cov, atol=1e-9)


def test_linear_chain_paths_match_to_round_off():
    g = Graph().add(
        Action("u", 2), Action("w", 2),
        Sensor("zx", 2, noise=0.1), Sensor("zy", 2, noise=0.2),
        RecursiveEstimator("y", 2, prior=([0.5, -0.5], [1.0, 1.0]), process=Velocity("w", 0.1), process_noise=1e-3),
        RecursiveEstimator("x", 2, prior=([0, 0], [1.0, 1.0]), process=Velocity("u", 0.1), process_noise=1e-3),
        DirectMeasurement("my", "y", "zy", 2),
        DirectMeasurement("mx", "x", "zx", 2),
        _Difference("coupling", ("x", "y"), 2, noise=0.05, updates=("x",)),
        Goal("g", ("x",), _cost),
    ).build()
    rng = np.random.default_rng(1)
    z = [{"zx": rng.normal(size=2), "zy": rng.normal(size=2)} for _ in range(4)]
    u = [{"u": rng.normal(size=2), "w": rng.normal(size=2)} for _ in range(4)]
    rows = check_paths(g, z, u, eps=1e-3)
    assert {r.action for r in rows} == {"u", "w"}
    _assert_rows(rows, LINEAR)


class _Difference(Interconnection):
    """``x − y`` (a linear coupling of two estimators)."""

    def residual(self, x, y):
        return x - y


# --- every interconnection of wtfg.factors, in a graph of its own ------------------------------------------

def _factor_graph(case, lag=None):
    """The factor's first input: estimator ``x0`` moved by action ``u``; its second estimator ``x1``, moved by
    ``w`` and measured directly; the rest sensors. ``lag``: the estimators' (default: filters, whose update is
    exactly the twin's; the smoother's relinearisations are tested below)."""
    ic = copy.copy(case.make())
    values = _inputs(case, 0)
    dims = [v.shape[1] for v in values]
    names = [f"x{k}" if k < 2 else f"s{k}" for k in range(len(dims))]
    ic.name, ic.inputs, ic.updates = "ic", tuple(names), ("x0",)
    ic.gate = None  # the sampled readings are not the model's; gating is tested elsewhere
    comps = [Action("u", dims[0]), Action("w", dims[1]),
             RecursiveEstimator("x0", dims[0], prior=(values[0][0], [0.05**2] * dims[0]), process=Velocity("u", 0.05),
                                lag=lag, process_noise=1e-4),
             RecursiveEstimator("x1", dims[1], prior=(values[1][0], [0.02**2] * dims[1]), process=Velocity("w", 0.05),
                                lag=lag, process_noise=1e-4),
             Sensor("z1", dims[1], noise=0.02**2), DirectMeasurement("m1", "x1", "z1", dims[1]), ic,
             Goal("g", ("x0",), _cost)]
    comps += [Sensor(n, d, noise=0.01**2) for n, d in zip(names[2:], dims[2:])]
    g = Graph().add(*comps).build()
    steps = 3
    rng = np.random.default_rng(0)
    z = [{"z1": values[1][0].numpy(), **{n: values[k][0].numpy() for k, n in enumerate(names) if k >= 2}}
         for _ in range(steps)]
    u = [{"u": 0.2 * rng.normal(size=dims[0]), "w": 0.2 * rng.normal(size=dims[1])} for _ in range(steps)]
    return g, z, u


LINEAR_FACTORS = {"DirectMeasurement-full"}


FACTORS = [c for c in IC_CASES if not c.id.startswith("DirectMeasurement-indices")]


@pytest.mark.parametrize("case", FACTORS, ids=lambda c: c.id)
def test_every_factor_s_paths_are_the_derivative_of_the_estimate(case):
    g, z, u = _factor_graph(case)
    linear = case.id in LINEAR_FACTORS
    rows = check_paths(g, z, u, eps=1e-3 if linear else 1e-6)
    assert {r.action for r in rows} == {"u", "w"}, "both paths (through x0's own action and through x1)"
    _assert_rows(rows, LINEAR if linear else NONLINEAR)


@pytest.mark.parametrize("case", [c for c in FACTORS if c.id.startswith(("RangeBearing2D", "BeaconRange"))],
                         ids=lambda c: c.id)
def test_a_smoother_s_paths_are_exact_until_it_relinearises_an_earlier_state(case):
    # a fixed-lag smoother relinearises a state that moved by more than 0.1 and re-solves the window;
    # the paths differentiate the filter step, and the step says when that happened
    g, z, u = _factor_graph(case, lag=5)
    first = check_paths(g, z[:1], u[:1], eps=1e-6)
    _assert_rows(first, NONLINEAR)
    flagged = [replay(g, z[:n], u[:n]).relinearized for n in range(1, len(z) + 1)]
    assert flagged[0] == ()  # nothing earlier to relinearise at the first update
    assert any(flagged), "the sighting moves the estimate enough for a relinearisation"
    for n in range(2, len(z) + 1):
        if not flagged[n - 1]:
            _assert_rows(check_paths(g, z[:n], u[:n], eps=1e-6), NONLINEAR)


@pytest.mark.parametrize("process", ["Velocity-gain", "Displacement", "PlanarOdometry", "PlanarOdometry-drift"])
def test_every_process_model_s_paths_are_the_derivative_of_the_estimate(process):
    if process == "PlanarOdometry":
        model, n, c, prior = PlanarOdometry("u"), 3, 2, [0.1, -0.2, 0.3]
    elif process == "PlanarOdometry-drift":
        model, n, c, prior = PlanarOdometry("u", heading_drift=True), 4, 2, [0.1, -0.2, 0.3, 0.02]
    elif process == "Displacement":
        model, n, c, prior = Displacement("u"), 3, 3, [0.1, -0.2, 0.3]
    else:
        model, n, c, prior = Velocity("u", 0.1, gain=[[1.0, 0.5], [0.0, -1.0], [2.0, 0.0]]), 3, 2, [0.0, 0.0, 0.0]
    g = Graph().add(Action("u", c), Sensor("z", 2, noise=0.05**2),
                    RecursiveEstimator("x", n, prior=(prior, [0.1**2] * n), process=model, process_noise=1e-4,
                                       lag=None),
                    DirectMeasurement("m", "x", "z", indices=(0, 1)), Goal("g", ("x",), _cost)).build()
    rng = np.random.default_rng(2)
    z = [{"z": rng.normal(scale=0.3, size=2)} for _ in range(3)]
    u = [{"u": rng.uniform(0.1, 0.5, size=c)} for _ in range(3)]
    linear = not process.startswith("PlanarOdometry")
    _assert_rows(check_paths(g, z, u, eps=1e-3 if linear else 1e-6), LINEAR if linear else NONLINEAR)


# --- the three task graphs, on recorded closed-loop steps -----------------------------------------------------

TASK_GRAPHS = {"search": ("pymunk", 10), "pressure-plate": ("pymunk", 10), "handover": ("robosuite", 5)}


@pytest.mark.parametrize("name", list(TASK_GRAPHS))
def test_task_graph_paths_are_the_derivative_of_the_estimate(name):
    pytest.importorskip(TASK_GRAPHS[name][0])
    from wtfg.episodes import play
    from wtfg.task import get_task

    task = get_task(name)
    eps = task.episodes(task.smoke_configs())
    try:
        rollout = play(eps, "aicon", 3).rollout
        z, u = recorded_steps(rollout)
        k = TASK_GRAPHS[name][1]
        # eps 1e-4: the map-entropy goals are large and their gradients tiny, so smaller steps drown in round-off;
        # gradients below 1e-7 (the handover's grasp goals into the other arm, ~1e-9) are compared absolutely
        rows = check_paths(eps.graph(3), z[:k], u[:k], eps=1e-4, atol=1e-7)
    finally:
        eps.close()
    assert len({r.action for r in rows}) >= 2
    _assert_rows(rows, NONLINEAR)
