"""The batched torch backend (wtfg.batched) against the GTSAM AiconGraph, copy by copy."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from wtfg.factors import DirectMeasurement, RangeBearing2D, Velocity

import wtfg
from wtfg.batched import BatchedGraph, steepest_actions
from wtfg.graph import REACQUIRE
from wtfg.rules import Steepest
from wtfg.wiring import GraphError

F64 = torch.float64
NAN = float("nan")


def _rel(t, r, z):
    return t - r - z


def _rel_jac(t, r, z):
    B, n = t.shape
    eye = torch.eye(n, dtype=t.dtype).expand(B, n, n)
    return eye, -eye, -eye


def _reach(x, t):
    d = t.mean - x.mean
    return 0.5 * (d * d).sum() + 0.1 * torch.trace(t.cov)


def linear_graph(lag=5) -> wtfg.Graph:
    """The bench_step demo graph: a velocity-driven 2-D robot with a position sensor and a static
    target seen through the linear relative measurement ``t - x - z`` (one-directional)."""
    return wtfg.Graph().add(
        wtfg.Action("v", 2, low=-1.0, high=1.0),
        wtfg.Sensor("p", 2, 0.05**2),
        wtfg.Sensor("zt", 2, 0.05**2),
        wtfg.RecursiveEstimator("x", 2, ([0.0, 0.0], [0.1**2] * 2), Velocity("v", 0.05), process_noise=0.02**2,
                                lag=lag),
        wtfg.RecursiveEstimator("t", 2, ([0.5, 0.0], [2.0**2] * 2), process_noise=1e-8, lag=lag),
        DirectMeasurement("x_p", "x", "p", 2),
        wtfg.FunctionInterconnection("t_rel", ("t", "x", "zt"), 2, _rel, jacobians=_rel_jac, updates=("t",)),
        wtfg.Goal("reach", ("x", "t"), _reach),
    )


def range_bearing_graph() -> wtfg.Graph:
    """The README tour's graph (range–bearing sighting of the target), every estimator a filter."""
    return wtfg.Graph().add(
        wtfg.Action("v", 2, low=-1.0, high=1.0),
        wtfg.Sensor("p", 2, noise=0.05**2),
        wtfg.Sensor("zt", 2, noise=[0.05**2, 0.05**2]),
        wtfg.RecursiveEstimator("x", 2, prior=([0, 0], [0.01, 0.01]), process=Velocity("v", dt=0.05),
                                process_noise=4e-4, lag=None),
        wtfg.RecursiveEstimator("t", 2, prior=([0.5, 0], [4.0, 4.0]), process_noise=1e-8, lag=None),
        DirectMeasurement("x_p", "x", "p", 2),
        RangeBearing2D("t_rb", "t", "x", "zt", updates=("t",)),
        wtfg.Goal("reach", ("x", "t"), lambda r, t: 0.5 * ((t.mean - r.mean) ** 2).sum()),
    )


class World:
    """``B`` synthetic worlds (one seed each): a robot moved by the actions, a static target; readings go
    missing at random."""

    def __init__(self, seeds, sighting="relative", dropout=0.3):
        self.rng = [np.random.default_rng(s) for s in seeds]
        self.robot = [np.zeros(2) for _ in seeds]
        self.target = []
        for rng in self.rng:
            a = rng.uniform(-math.pi, math.pi)
            self.target.append(rng.uniform(1.0, 1.8) * np.array([math.cos(a), math.sin(a)]))
        self.sighting, self.dropout = sighting, dropout

    def move(self, u: torch.Tensor, dt=0.05):
        for b in range(len(self.rng)):
            self.robot[b] = self.robot[b] + dt * u[b].numpy()

    def measure(self):
        """``{sensor: (B, 2)}`` with NaN rows for the missing readings, and each copy's dict for GTSAM."""
        rows = {"p": [], "zt": []}
        for b, rng in enumerate(self.rng):
            p = self.robot[b] + rng.normal(0, 0.05, 2)
            d = self.target[b] - self.robot[b]
            if self.sighting == "relative":
                zt = d + rng.normal(0, 0.05, 2)
            else:
                zt = np.array([np.hypot(*d), math.atan2(d[1], d[0])]) + rng.normal(0, 0.05, 2)
            rows["p"].append(p if rng.random() > self.dropout else np.full(2, NAN))
            rows["zt"].append(zt if rng.random() > self.dropout else np.full(2, NAN))
        batch = {k: torch.tensor(np.array(v), dtype=F64) for k, v in rows.items()}
        per_copy = [{k: (None if bool(torch.isnan(v[b]).any()) else v[b]) for k, v in batch.items()}
                    for b in range(len(self.rng))]
        return batch, per_copy


def _actions(rng, B):
    return {"v": torch.tensor(rng.uniform(-1, 1, (B, 2)), dtype=F64)}


def test_linear_graph_matches_gtsam_per_copy_for_200_steps_with_missing_readings():
    B, steps = 8, 200
    world = World(range(B))
    batched = BatchedGraph(linear_graph().build(), batch=B)
    singles = [linear_graph().build() for _ in range(B)]  # GTSAM, lag-5 smoothers
    rng = np.random.default_rng(99)
    u = {"v": torch.zeros(B, 2, dtype=F64)}
    missing = 0
    for k in range(steps):
        world.move(u["v"])
        z, per_copy = world.measure()
        missing += int(torch.isnan(z["p"][:, 0]).sum() + torch.isnan(z["zt"][:, 0]).sum())
        out = batched.step(z, u)
        for b, g in enumerate(singles):
            ref = g.step(per_copy[b], {"v": u["v"][b]})
            for n in ("x", "t"):
                np.testing.assert_allclose(out.beliefs[n].mean[b].numpy(), ref.beliefs[n].mean.numpy(), rtol=0,
                                           atol=1e-9, err_msg=f"mean {n} copy {b} step {k}")
                np.testing.assert_allclose(out.beliefs[n].cov[b].numpy(), ref.beliefs[n].cov.numpy(), rtol=0,
                                           atol=1e-9, err_msg=f"cov {n} copy {b} step {k}")
            for i, p in enumerate(batched.paths):
                np.testing.assert_allclose(out.paths.gradients[i][b].numpy(), ref.paths.gradients[i].numpy(),
                                           rtol=0, atol=1e-8, err_msg=f"path {p} copy {b} step {k}")
            assert abs(float(out.goal_costs["reach"][b]) - ref.goal_costs["reach"]) < 1e-9
        u = _actions(rng, B)
    assert missing > 0.2 * 2 * B * steps  # the readings really went missing
    assert [str(p) for p in batched.paths] == [str(p) for p in singles[0].paths]
    assert out.paths.stacked().shape == (B, len(batched.paths), 2)


def test_nonlinear_range_bearing_matches_gtsam_filters():
    B, steps = 8, 60
    world = World(range(10, 10 + B), sighting="range-bearing", dropout=0.2)
    batched = BatchedGraph(range_bearing_graph().build(), batch=B)
    singles = [range_bearing_graph().build() for _ in range(B)]
    u = {"v": torch.zeros(B, 2, dtype=F64)}
    for k in range(steps):
        world.move(u["v"])
        z, per_copy = world.measure()
        out = batched.step(z, u)
        refs = [g.step(per_copy[b], {"v": u["v"][b]}) for b, g in enumerate(singles)]
        for b, ref in enumerate(refs):
            for n in ("x", "t"):
                got, want = out.beliefs[n].mean[b].numpy(), ref.beliefs[n].mean.numpy()
                assert np.abs(got - want).max() <= 1e-6 * max(1.0, np.abs(want).max()), (n, b, k, got, want)
            for i in range(len(batched.paths)):
                np.testing.assert_allclose(out.paths.gradients[i][b].numpy(), ref.paths.gradients[i].numpy(),
                                           rtol=1e-6, atol=1e-9)
        u = steepest_actions(out.paths, 60.0, batched)  # closed loop: each copy its own steepest path
        rule = Steepest(60.0, incremental=False)
        for b, ref in enumerate(refs):  # the vectorised rule is the one-copy rule
            np.testing.assert_allclose(u["v"][b].numpy(), rule(singles[b], ref, {})["v"].numpy(), atol=1e-6)


def _run(graph_factory, B, seeds, steps, gradients=True):
    world = World(seeds)
    g = BatchedGraph(graph_factory().build(), batch=B)
    rng = np.random.default_rng(list(seeds))
    u = {"v": torch.zeros(B, 2, dtype=F64)}
    outs = []
    for _ in range(steps):
        world.move(u["v"])
        z, _ = world.measure()
        outs.append(g.step(z, u, gradients=gradients))
        u = {"v": torch.tensor(rng.uniform(-1, 1, (B, 2)), dtype=F64)}
    return outs


def test_results_do_not_depend_on_the_batch_size():
    B, steps = 8, 30
    world = World(range(B))
    big = BatchedGraph(linear_graph().build(), batch=B)
    ones = [BatchedGraph(linear_graph().build(), batch=1) for _ in range(B)]
    rng = np.random.default_rng(5)
    u = {"v": torch.zeros(B, 2, dtype=F64)}
    for _ in range(steps):
        world.move(u["v"])
        z, _ = world.measure()
        out = big.step(z, u)
        for b, one in enumerate(ones):
            o = one.step({k: v[b:b + 1] for k, v in z.items()}, {"v": u["v"][b:b + 1]})
            for n in ("x", "t"):
                torch.testing.assert_close(out.beliefs[n].mean[b], o.beliefs[n].mean[0], rtol=0, atol=1e-13)
                torch.testing.assert_close(out.beliefs[n].cov[b], o.beliefs[n].cov[0], rtol=0, atol=1e-13)
            torch.testing.assert_close(out.paths.stacked()[b], o.paths.stacked()[0], rtol=0, atol=1e-13)
        u = _actions(rng, B)


def test_an_outlier_is_gated_in_its_copy_only_with_the_reacquire_rule():
    B, bad = 8, 3
    world = World(range(B), dropout=0.0)
    batched = BatchedGraph(linear_graph().build(), batch=B)
    clean = BatchedGraph(linear_graph().build(), batch=B)
    single = linear_graph().build()  # copy `bad` on GTSAM
    batched_missing = BatchedGraph(linear_graph().build(), batch=B)  # copy `bad`'s reading missing instead
    u = {"v": torch.zeros(B, 2, dtype=F64)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k in range(3 + REACQUIRE + 1):  # the outliers, the last one re-acquired
            z, _ = world.measure()
            zo = {n: v.clone() for n, v in z.items()}
            outlier = 3 <= k < 3 + REACQUIRE + 1  # REACQUIRE rejected, then one accepted
            if outlier:
                zo["p"][bad] = 1e6
            out = batched.step(zo, u)
            ref = clean.step(z, u)
            one = single.step({n: v[bad] for n, v in zo.items()}, {"v": u["v"][bad]})
            rejected = out.rejected["x_p"]
            expect = outlier and k < 3 + REACQUIRE
            assert rejected.tolist() == [b == bad and expect for b in range(B)], (k, rejected)
            assert ("x_p" in one.rejected) == expect
            others = torch.arange(B) != bad
            for n in ("x", "t"):  # the other copies are the clean run; copy `bad` is GTSAM's on its readings
                torch.testing.assert_close(out.beliefs[n].mean[others], ref.beliefs[n].mean[others], rtol=0,
                                           atol=1e-12)
                np.testing.assert_allclose(out.beliefs[n].mean[bad].numpy(), one.beliefs[n].mean.numpy(), rtol=1e-9,
                                           atol=1e-9)
                np.testing.assert_allclose(out.beliefs[n].cov[bad].numpy(), one.beliefs[n].cov.numpy(), rtol=1e-9,
                                           atol=1e-9)
            if expect:  # a rejected reading is a missing one in that copy (until it re-acquires)
                gone = (torch.arange(B) == bad)[:, None]
                zm = {n: torch.where(gone, NAN, v) if n == "p" else v for n, v in z.items()}
            miss = batched_missing.step(zm if expect else zo, u)
            for n in ("x", "t"):
                if k < 3 + REACQUIRE:
                    assert torch.equal(out.beliefs[n].mean, miss.beliefs[n].mean)
                    assert torch.equal(out.beliefs[n].cov, miss.beliefs[n].cov)
    assert batched.rejections["x_p"].tolist() == [REACQUIRE if b == bad else 0 for b in range(B)]
    assert single.rejections["x_p"] == REACQUIRE


def test_reset_of_some_copies_and_all_or_nothing():
    B = 4
    g = BatchedGraph(linear_graph().build(), batch=B)
    z = {"p": torch.ones(B, 2, dtype=F64), "zt": torch.ones(B, 2, dtype=F64)}
    u = {"v": torch.full((B, 2), 0.5, dtype=F64)}
    for _ in range(3):
        g.step(z, u)
    moved = g.mean["x"].clone()
    g.reset(envs=torch.tensor([False, True, False, True]))
    prior = g.structure.estimators["x"].prior
    assert torch.equal(g.mean["x"][1], prior.mean) and torch.equal(g.cov["x"][3], prior.cov)
    assert torch.equal(g.mean["x"][0], moved[0]) and g.step_count.tolist() == [3, 0, 3, 0]
    # a fresh copy after the reset equals a fresh graph
    fresh = BatchedGraph(linear_graph().build(), batch=B)
    a, b = g.step(z, u), fresh.step(z, u)
    torch.testing.assert_close(a.beliefs["t"].mean[1], b.beliefs["t"].mean[1], rtol=0, atol=0)
    # a goal that fails in one copy undoes the whole step, in every copy
    parts = [linear_graph()[n] for n in ("v", "p", "zt", "x", "t", "x_p", "t_rel")]
    g2 = BatchedGraph(wtfg.Graph().add(*parts, wtfg.Goal("reach", ("x", "t"), lambda x, t: torch.log(x.mean[0])))
                      .build(), batch=B)
    p = torch.full((B, 2), 0.05, dtype=F64)
    g2.step({"p": p})
    before = {n: (g2.mean[n].clone(), g2.cov[n].clone()) for n in g2.order}
    p[2, 0] = -0.1  # copy 2's robot estimate goes negative: log is NaN there
    with pytest.raises(FloatingPointError, match=r"copies \[2\]"):
        g2.step({"p": p})
    assert all(torch.equal(g2.mean[n], before[n][0]) and torch.equal(g2.cov[n], before[n][1]) for n in g2.order)
    assert g2.step_count.tolist() == [1] * B


def test_goals_vmap_or_loop_give_the_same_costs_and_gradients():
    def branchy(x, t):  # data-dependent Python control flow: vmap cannot trace it, the loop runs it
        d = t.mean - x.mean
        return 0.5 * (d * d).sum() if float(d[0]) < 1e9 else d.sum()

    parts = [linear_graph()[n] for n in ("v", "p", "zt", "x", "t", "x_p", "t_rel")]
    plain = BatchedGraph(wtfg.Graph().add(*parts, wtfg.Goal("reach", ("x", "t"), lambda x, t: 0.5 * (
        (t.mean - x.mean) ** 2).sum())).build(), batch=4)
    looped = BatchedGraph(wtfg.Graph().add(*parts, wtfg.Goal("reach", ("x", "t"), branchy,
                                                             available=lambda x, t: bool(x.mean[0] < 10))).build(),
                          batch=4)
    z = {"p": torch.randn(4, 2, dtype=F64), "zt": torch.randn(4, 2, dtype=F64)}
    u = {"v": torch.randn(4, 2, dtype=F64)}
    a, b = plain.step(z, u), looped.step(z, u)
    assert plain.goal_modes == {"reach": "vmap"} and looped.goal_modes == {"reach": "loop"}
    torch.testing.assert_close(a.goal_costs["reach"], b.goal_costs["reach"])
    torch.testing.assert_close(a.paths.stacked(), b.paths.stacked())
    assert b.goal_available["reach"].all()


def test_bad_input_names_the_problem():
    g = BatchedGraph(linear_graph().build(), batch=4)
    with pytest.raises(GraphError, match=r"\(B, m\) = \(4, 2\)"):
        g.step({"p": torch.zeros(2, dtype=F64)})
    with pytest.raises(KeyError, match="gps"):
        g.step({"gps": torch.zeros(4, 2, dtype=F64)})
    with pytest.raises(GraphError, match=r"\(B, d\) = \(4, 2\)"):
        g.step({}, {"v": torch.zeros(3, 2, dtype=F64)})
    with pytest.raises(GraphError, match="not finite in copies \\[1\\]"):
        g.step({}, {"v": torch.tensor([[0, 0], [NAN, 0], [0, 0], [0, 0]], dtype=F64)})
    with pytest.raises(ValueError, match="positive integer"):
        BatchedGraph(linear_graph().build(), batch=0)
    assert int(g.step_count.sum()) == 0


def test_graph_build_picks_the_backend():
    from wtfg.factors import Velocity

    g = wtfg.Graph().add(
        wtfg.Action("v", 2),
        wtfg.RecursiveEstimator("x", 2, ([0, 0], [1, 1]), Velocity("v", 0.1), process_noise=1e-3),
        wtfg.Goal("home", ("x",), lambda x: (x.mean ** 2).sum()),
    )
    assert isinstance(g.build(), wtfg.AiconGraph)
    batched = g.build(backend="torch", batch=3)
    assert isinstance(batched, BatchedGraph) and batched.batch == 3
    for bad, match in [({"backend": "torch"}, "needs batch"), ({"batch": 3}, "backend='torch'"),
                       ({"backend": "jax", "batch": 2}, "unknown backend")]:
        with pytest.raises(ValueError, match=match):
            g.build(**bad)


def test_iterated_updates_converge_to_the_map_of_one_nonlinear_step():
    """With ``iterations=k`` an update is the iterated EKF: relinearised at its own estimate it converges to the
    minimiser of ``‖x − μ⁻‖²_{P⁻} + ‖h(x) − z‖²_R`` (scipy, independent), which one EKF step misses."""
    import numpy as np
    from scipy.optimize import minimize
    from wtfg.factors import BeaconRange

    import wtfg

    prior_mean, prior_var, noise = np.array([0.0, 0.0]), 4.0, 0.01
    beacons = [(3.0, 0.0), (0.0, 2.5)]
    world = wtfg.Graph().add(
        *[wtfg.Sensor(f"r{i}", 1, noise) for i in range(2)],
        wtfg.RecursiveEstimator("x", 2, (prior_mean.tolist(), [prior_var, prior_var]), process_noise=1e-9),
        *[BeaconRange(f"range{i}", "x", f"r{i}", position=b) for i, b in enumerate(beacons)],
    ).build()
    truth = np.array([1.5, 1.2])
    z = {f"r{i}": torch.tensor([[float(np.hypot(*(np.array(b) - truth)))]], dtype=torch.float64)
         for i, b in enumerate(beacons)}

    def objective(x):
        P = prior_var + 1e-9
        r = [z[f"r{i}"].item() - np.hypot(*(np.array(b) - x)) for i, b in enumerate(beacons)]
        return float(((x - prior_mean) ** 2).sum() / P + sum(v * v for v in r) / noise)

    best = minimize(objective, prior_mean + 0.1, method="BFGS", options={"gtol": 1e-12}).x
    one = BatchedGraph(world, batch=1).step(z).beliefs["x"].mean[0].numpy()
    it = BatchedGraph(world, batch=1, iterations=20).step(z).beliefs["x"].mean[0].numpy()
    assert np.abs(it - best).max() < 1e-6, (it, best)
    assert np.abs(one - best).max() > 1e-3  # one step is not there: the test can tell them apart
    with pytest.raises(ValueError, match="iterations"):
        BatchedGraph(world, batch=1, iterations=0)


def _map_graph(prior_cov=None) -> wtfg.Graph:
    """Two 3-cell occupancy bands of a 6-cell grid sensor (the search map's shape, small), read by
    ``MaskedGridObservation``, and a goal on their means."""
    from wtfg.factors import MaskedGridObservation

    g = wtfg.Graph().add(wtfg.Sensor("seen", 6, exact=True), wtfg.Sensor("values", 6, [0.01, 0.02, 0.03] * 2))
    for b in range(2):
        cov = prior_cov if prior_cov is not None else [0.25, 0.3, 0.2]
        g.add(wtfg.RecursiveEstimator(f"band_{b}", 3, ([0.5] * 3, cov), process_noise=[1e-4, 2e-4, 1e-4]),
              MaskedGridObservation(f"grid_{b}", f"band_{b}", "seen", "values", 3, start=3 * b))
    g.add(wtfg.Action("v", 2), wtfg.Sensor("p", 2, 0.01),
          wtfg.RecursiveEstimator("x", 2, ([0, 0], [1, 1]), Velocity("v", 0.1), process_noise=1e-3),
          DirectMeasurement("x_p", "x", "p", 2))
    return g.add(wtfg.Goal("map", ("x", "band_0", "band_1"),
                           lambda x, a, b: (x.mean * x.mean).sum() * (a.mean * b.mean).sum()))


def test_elementwise_estimators_update_as_the_dense_algebra_does():
    """The map bands (a static process, diagonal noises, a factor elementwise in them) are updated component by
    component; on 60 steps of random masks, readings missing per copy and an outlier the gate rejects, means,
    covariances, rejections, goal costs and path gradients equal the dense update's to 1e-14."""
    B = 6
    fast, dense = BatchedGraph(_map_graph().build(), batch=B), BatchedGraph(_map_graph().build(), batch=B)
    assert fast._elementwise == {"band_0", "band_1"}
    dense._elementwise = set()
    g = torch.Generator().manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k in range(60):
            seen = (torch.rand(B, 6, generator=g) < 0.6).to(F64)
            values = (torch.rand(B, 6, generator=g) < 0.3).to(F64)
            values[torch.rand(B, generator=g) < 0.2] = NAN  # no reading in those copies
            if k == 30:
                values[2] = 50.0  # an outlier: rejected in copy 2
                seen[2] = 1.0
            z = {"seen": seen, "values": values, "p": torch.randn(B, 2, generator=g, dtype=F64)}
            u = {"v": torch.randn(B, 2, generator=g, dtype=F64)}
            a, b = fast.step(z, u), dense.step(z, u)
            for n in a.beliefs:
                torch.testing.assert_close(a.beliefs[n].mean, b.beliefs[n].mean, atol=1e-14, rtol=0)
                torch.testing.assert_close(a.beliefs[n].cov, b.beliefs[n].cov, atol=1e-14, rtol=0)
            assert all(torch.equal(a.rejected[n], b.rejected[n]) for n in a.rejected)
            torch.testing.assert_close(a.goal_costs["map"], b.goal_costs["map"], atol=1e-14, rtol=0)
            torch.testing.assert_close(a.paths.stacked(), b.paths.stacked(), atol=1e-14, rtol=0)
    assert int(fast.rejections["grid_0"][2] + fast.rejections["grid_1"][2]) >= 1
    # a correlated prior given at a reset: the dense update from then on
    full = torch.tensor([[0.25, 0.1, 0.0], [0.1, 0.3, 0.0], [0.0, 0.0, 0.2]], dtype=F64)
    fast.reset(priors={"band_0": wtfg.Belief(torch.full((3,), 0.5, dtype=F64), full)})
    assert fast._elementwise == {"band_1"}
