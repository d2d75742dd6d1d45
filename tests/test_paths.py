"""Gradient paths: path sums equal the full gradient, an analytic check, compositionality, metadata."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from wtfg.factors import DirectMeasurement, Velocity

from wtfg import (
    Action,
    ActionPaths,
    FunctionInterconnection,
    Goal,
    GradientPath,
    Graph,
    RecursiveEstimator,
    Sensor,
)

F64 = torch.float64
DT = 0.2


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=float), dtype=F64)


# ----------------------------------------------------------------------------------------------
# Random graphs


def _coupling(rng, name: str, i: str, di: int, reads: list[tuple[str, int]], kind: str, updates):
    """A random interconnection updating ``i`` from the estimators in ``reads``."""
    m = int(rng.integers(1, 4))
    A = _t(rng.normal(size=(m, di)))
    Bs = [_t(rng.normal(size=(m, d))) for _, d in reads]
    c = _t(rng.normal(size=di)) * 0.3
    if kind == "linear":
        def res(x, *ys):
            return x @ A.T - sum(y @ B.T for y, B in zip(ys, Bs))
    elif kind == "tanh":
        def res(x, *ys):
            return x @ A.T - torch.tanh(sum(y @ B.T for y, B in zip(ys, Bs)))
    elif kind == "sin":
        def res(x, *ys):
            return x @ A.T - sum(torch.sin(y) @ B.T for y, B in zip(ys, Bs))
    else:  # product: the updated state scaled by a function of the others, and products of the others
        def res(x, *ys):
            proj = [y @ B.T for y, B in zip(ys, Bs)]
            prod = proj[0] if len(proj) == 1 else proj[0] * proj[1]
            return (x @ A.T) * (1.0 + 0.2 * torch.tanh(x @ c).unsqueeze(1)) - prod
    inputs = (i, *(n for n, _ in reads))
    return FunctionInterconnection(name, inputs, m, res, noise=float(rng.uniform(0.05, 0.3)), updates=updates)


def random_components(seed: int):
    """Components of a random AICON graph and a data generator for it."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 7))
    dims = [int(d) for d in rng.integers(1, 4, size=n)]
    n_act = int(rng.integers(1, 3))
    act_dims = [int(d) for d in rng.integers(1, 4, size=n_act)]
    names = [f"e{i}" for i in range(n)]
    comps: list = [Action(f"a{j}", d) for j, d in enumerate(act_dims)]
    drive = {0: 0}
    if n_act == 2:
        drive[int(rng.integers(1, n))] = 1
    for i in range(1, n):
        if i not in drive and rng.random() < 0.3:
            drive[i] = int(rng.integers(0, n_act))
    for i, (name, d) in enumerate(zip(names, dims)):
        if i in drive:
            j = drive[i]
            process = Velocity(f"a{j}", DT, gain=rng.normal(size=(d, act_dims[j])))
        else:
            process = None
        prior = (rng.normal(size=d), np.diag(rng.uniform(0.5, 2.0, size=d)))
        kw = {} if process is None else {"process": process}
        comps.append(RecursiveEstimator(name, d, prior, process_noise=float(rng.uniform(1e-3, 1e-2)), **kw))
    sensors = []
    for i, (name, d) in enumerate(zip(names, dims)):
        if rng.random() < 0.8:
            s = f"s{i}"
            comps.append(Sensor(s, d, float(rng.uniform(0.02, 0.2))))
            if rng.random() < 0.5:
                comps.append(DirectMeasurement(f"m{i}", name, s, d))
            else:
                comps.append(FunctionInterconnection(f"m{i}", (name, s), d, lambda x, z: x + 0.3 * torch.sin(x) - z))
            sensors.append((s, d))
    kinds = ("linear", "tanh", "sin", "product")
    for i in range(1, n):
        j = int(rng.integers(0, i))
        reads = [(names[j], dims[j])]
        if i >= 2 and rng.random() < 0.3:
            k = int(rng.choice([k for k in range(i) if k != j]))
            reads.append((names[k], dims[k]))
        updates = [names[i]] if rng.random() < 0.5 else None
        kind = kinds[int(rng.integers(0, 4))]
        comps.append(_coupling(rng, f"c{i}", names[i], dims[i], reads, kind, updates))
        if rng.random() < 0.3:  # a second, one-directional link to some earlier estimator
            k = int(rng.integers(0, i))
            comps.append(_coupling(rng, f"c{i}b", names[i], dims[i], [(names[k], dims[k])], "tanh", [names[i]]))
    targets = [_t(rng.normal(size=d)) for d in dims]
    comps.append(Goal(
        "g_all", tuple(names),
        lambda *bs: sum(((b.mean - t) ** 2).sum() for b, t in zip(bs, targets)) + 0.1 * torch.sin(bs[0].mean).sum(),
    ))
    comps.append(Goal("g_cov", (names[-1],), lambda b: torch.trace(b.cov) + 0.05 * (b.mean**2).sum()))
    pa, pb = (names[int(k)] for k in rng.choice(n, size=2, replace=True))
    comps.append(Goal("g_pair", (pa, pb), lambda x, y: (x.mean[0] * y.mean[-1] - 0.5) ** 2))

    def data(steps: int, rng_seed: int):
        r = np.random.default_rng(rng_seed)
        out = []
        for _ in range(steps):
            z = {s: r.normal(size=d) for s, d in sensors if r.random() < 0.7}
            u = {f"a{j}": r.normal(size=d) for j, d in enumerate(act_dims)}
            out.append((z, u))
        return out

    return comps, data


@pytest.mark.parametrize("seed", range(10))
def test_path_gradients_sum_to_total_gradient_on_random_graphs(seed):
    comps, data = random_components(seed)
    world = Graph().add(*comps).build()
    assert len(world.estimators) >= 2 and world.paths
    nonzero = 0
    for z, u in data(4, seed + 100):
        res = world.step(z, u)
        totals = world.total_gradients()
        assert set(totals) == {(g, a) for g in world.goals for a in world.actions}
        for (g, a), total in totals.items():
            got = res.paths.goal_total(g, a)
            assert got.shape == (world.actions[a].dim,)
            torch.testing.assert_close(got, total, atol=1e-8, rtol=1e-8, msg=lambda m, g=g, a=a: f"{g} -> {a}: {m}")
            nonzero += bool(total.abs().max() > 1e-6)
    assert nonzero > 0


def test_random_graphs_cover_nonlinear_two_directional_and_multi_action_cases():
    """The seeds above really mix the cases the test is meant to cover."""
    seen = {"two_directional": 0, "one_directional": 0, "two_actions": 0, "three_inputs": 0, "big": 0}
    for seed in range(10):
        comps, _ = random_components(seed)
        ics = [c for c in comps if isinstance(c, FunctionInterconnection) and c.name.startswith("c")]
        seen["two_directional"] += any(c.updates is None for c in ics)
        seen["one_directional"] += any(c.updates is not None for c in ics)
        seen["two_actions"] += sum(isinstance(c, Action) for c in comps) == 2
        seen["three_inputs"] += any(len(c.inputs) == 3 for c in ics)
        seen["big"] += sum(isinstance(c, RecursiveEstimator) for c in comps) >= 4
    assert all(v > 0 for v in seen.values()), seen


def test_covariance_goal_gradient_flows_through_nonlinear_interconnection():
    """trace(Σ_y) depends on the action when y reads x through a nonlinear regularity."""
    world = Graph().add(
        Action("a", 2),
        Sensor("zx", 2, 0.1),
        RecursiveEstimator("x", 2, ([0.3, -0.4], [1.0, 1.0]), Velocity("a", DT), 1e-3),
        RecursiveEstimator("y", 1, ([0.0], [2.0]), process_noise=1e-3),
        DirectMeasurement("mx", "x", "zx", 2),
        FunctionInterconnection("c", ("y", "x"), 1, lambda y, x: y - torch.tanh(x[:, :1] * x[:, 1:]), noise=0.05,
                                updates=["y"]),
        Goal("g_cov", ("y",), lambda b: torch.trace(b.cov)),
    ).build()
    res = world.step({"zx": [0.5, 0.2]}, {"a": [1.0, -0.5]})
    total = world.total_gradients()[("g_cov", "a")]
    assert total.abs().max() > 1e-6
    torch.testing.assert_close(res.paths.goal_total("g_cov", "a"), total, atol=1e-10, rtol=1e-10)
    assert [p.trace for p in world.paths] == [("g_cov", "y", "x", "a")]


# ----------------------------------------------------------------------------------------------
# Analytic gradient on a linear graph


def test_path_gradients_equal_analytic_kalman_sensitivities():
    rng = np.random.default_rng(11)
    S = rng.normal(size=(2, 3))
    Mx = rng.normal(size=(2, 2))
    Rx, Ry = np.diag([0.05, 0.1]), np.diag([0.2, 0.07])
    Qx, Qy = 1e-2, 1e-3
    t = np.array([1.0, -2.0])
    world = Graph().add(
        Action("a", 3),
        Sensor("zx", 2, Rx),
        Sensor("zy", 2, Ry),
        RecursiveEstimator("x", 2, ([0.1, 0.2], [1.0, 0.5]), Velocity("a", DT, gain=S), Qx),
        RecursiveEstimator("y", 2, ([0.0, 1.0], [2.0, 2.0]), process_noise=Qy),
        DirectMeasurement("mx", "x", "zx", 2, gate=None),  # random readings: every one used, as the reference
        FunctionInterconnection("c", ("y", "x", "zy"), 2, lambda y, x, z: y - x @ _t(Mx).T - z, updates=["y"],
                                gate=None),
        Goal("gx", ("x",), lambda b: 0.5 * ((b.mean - _t(t)) ** 2).sum()),
        Goal("gy", ("y",), lambda b: (b.mean**3).sum()),
    ).build()
    B = DT * S
    H = np.eye(2)
    mx, Px = np.array([0.1, 0.2]), np.diag([1.0, 0.5])
    my, Py = np.array([0.0, 1.0]), np.diag([2.0, 2.0])
    for k in range(6):
        u = rng.normal(size=3)
        z = {}
        if k % 2 == 0:
            z["zx"] = rng.normal(size=2)
        if k % 3 != 1:
            z["zy"] = rng.normal(size=2)
        res = world.step(z, {"a": u})
        # x: predict, update (K = 0 when the sensor is missing)
        mx, Px = mx + B @ u, Px + Qx * np.eye(2)
        Kx = Px @ H.T @ np.linalg.inv(H @ Px @ H.T + Rx) if "zx" in z else np.zeros((2, 2))
        if "zx" in z:
            mx = mx + Kx @ (z["zx"] - H @ mx)
        Px = (np.eye(2) - Kx @ H) @ Px
        dx_da = (np.eye(2) - Kx @ H) @ B
        # y: x's estimate is a measurement of y with covariance Ry + Mx Px Mxᵀ
        Py = Py + Qy * np.eye(2)
        if "zy" in z:
            Reff = Ry + Mx @ Px @ Mx.T
            Ky = Py @ np.linalg.inv(Py + Reff)
            my = my + Ky @ (Mx @ mx + z["zy"] - my)
            Py = (np.eye(2) - Ky) @ Py
        else:
            Ky = np.zeros((2, 2))
        dy_dx = Ky @ Mx
        np.testing.assert_allclose(res.beliefs["x"].mean.numpy(), mx, atol=1e-9)
        np.testing.assert_allclose(res.beliefs["y"].mean.numpy(), my, atol=1e-9)
        grads = {p.trace: g for p, g in zip(res.paths.paths, res.paths.gradients)}
        assert set(grads) == {("gx", "x", "a"), ("gy", "y", "x", "a")}
        np.testing.assert_allclose(grads[("gx", "x", "a")].numpy(), dx_da.T @ (mx - t), rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(
            grads[("gy", "y", "x", "a")].numpy(), (dy_dx @ dx_da).T @ (3 * my**2), rtol=1e-9, atol=1e-10
        )
        if "zy" in z:
            assert np.abs(grads[("gy", "y", "x", "a")].numpy()).max() > 1e-6


# ----------------------------------------------------------------------------------------------
# Compositionality


def _extension(last: str, last_dim: int):
    W = _t(np.random.default_rng(99).normal(size=(2, last_dim)))
    return [
        RecursiveEstimator("new", 2, ([0.0, 0.0], [1.0, 1.0]), process_noise=1e-3),
        Sensor("s_new", 2, 0.1),
        DirectMeasurement("m_new", "new", "s_new", 2),
        FunctionInterconnection("feed_new", ("new", last), 2, lambda y, x: y - torch.tanh(x @ W.T), noise=0.1,
                                updates=["new"]),
        Goal("g_new", ("new",), lambda b: ((b.mean - 1.0) ** 2).sum() + torch.trace(b.cov)),
    ]


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_adding_a_downstream_estimator_keeps_existing_paths_and_gradients(seed):
    comps, data = random_components(seed)
    ests = [c for c in comps if isinstance(c, RecursiveEstimator)]
    reader = ests[len(ests) // 2]
    first = Graph().add(*comps).build()
    second = Graph().add(*comps, *_extension(reader.name, reader.dim)).build()
    assert [n for n in second.order if n != "new"] == list(first.order)
    old = set(first.paths)
    assert old < set(second.paths)
    assert all(p.passes("new") for p in set(second.paths) - old)
    assert any(p.goal == "g_new" for p in second.paths)
    rng = np.random.default_rng(seed + 7)
    for z, u in data(4, seed + 200):
        r1 = first.step(z, u)
        r2 = second.step({**z, "s_new": rng.normal(size=2)}, u)
        for n in first.estimators:
            assert torch.equal(r1.beliefs[n].mean, r2.beliefs[n].mean)
            assert torch.equal(r1.beliefs[n].cov, r2.beliefs[n].cov)
        g2 = dict(zip(r2.paths.paths, r2.paths.gradients))
        for p, g in zip(r1.paths.paths, r1.paths.gradients):
            torch.testing.assert_close(g2[p], g, atol=1e-12, rtol=0, msg=lambda m, p=p: f"{p}: {m}")
        assert any(g2[p].abs().max() > 0 for p in set(second.paths) - old)
        for g in first.goals:
            assert r1.goal_costs[g] == r2.goal_costs[g]


# ----------------------------------------------------------------------------------------------
# Path metadata


def _two_action_graph(available):
    return Graph().add(
        Action("v", 2),
        Action("w", 1),
        Sensor("zx", 2, 0.1),
        Sensor("zy", 1, 0.1),
        RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("v", DT), 1e-3),
        RecursiveEstimator("y", 1, ([0.5], [1.0]), Velocity("w", DT), 1e-3),
        RecursiveEstimator("r", 2, ([0.0, 0.0], [1.0, 1.0]), process_noise=1e-3),
        DirectMeasurement("mx", "x", "zx", 2),
        DirectMeasurement("my", "y", "zy", 1),
        FunctionInterconnection("rel", ("r", "x", "y"), 2, lambda r, x, y: r - x * torch.sin(y), noise=0.05,
                                updates=["r"]),
        Goal("reach", ("r",), lambda b: (b.mean**2).sum()),
        Goal("maybe", ("y", "x"), lambda y, x: (y.mean * x.mean).sum(), available=available),
    ).build()


def test_path_traces_start_with_goal_and_end_with_action():
    world = _two_action_graph(None)
    s = world.structure
    assert world.paths and all(isinstance(p, GradientPath) for p in world.paths)
    for p in world.paths:
        assert p.trace[0] == p.goal and p.goal in world.goals
        assert p.trace[-1] == p.action and p.action in world.actions
        assert p.estimators and all(e in world.estimators for e in p.estimators)
        assert p.estimators[0] in world.goals[p.goal].inputs
        for a, b in zip(p.estimators, p.estimators[1:]):
            assert b in s.depends[a]
        assert p.action in s.drives[p.estimators[-1]]
        assert str(p) == " → ".join(p.trace)
    assert len(set(world.paths)) == len(world.paths)
    assert {p.trace for p in world.paths} == {
        ("reach", "r", "x", "v"), ("reach", "r", "y", "w"), ("maybe", "y", "w"), ("maybe", "x", "v"),
    }


def test_for_action_stacks_the_paths_of_one_action():
    world = _two_action_graph(None)
    res = world.step({"zx": [0.1, 0.2], "zy": [0.3]}, {"v": [1.0, -1.0], "w": [0.5]})
    pg = res.paths
    assert set(pg.actions()) == {"v", "w"}
    for a, d in (("v", 2), ("w", 1)):
        ap = pg.for_action(a)
        assert isinstance(ap, ActionPaths) and ap.action == a
        idx = [i for i, p in enumerate(pg.paths) if p.action == a]
        assert len(ap) == len(idx) == 2
        assert ap.paths == tuple(pg.paths[i] for i in idx)
        assert ap.gradients.shape == (2, d) and ap.gradients.dtype == F64
        assert torch.equal(ap.gradients, torch.stack([pg.gradients[i] for i in idx]))
        assert ap.available.dtype == torch.bool and ap.available.shape == (2,) and bool(ap.available.all())
        assert ap.gradients.abs().max() > 0
    with pytest.raises(KeyError, match="no gradient path ends in action 'nope'"):
        pg.for_action("nope")


def test_unavailable_goal_exposes_zero_gradients():
    gate = {"open": False}
    world = _two_action_graph(lambda y, x: gate["open"])
    ref = _two_action_graph(None)
    z, u = {"zx": [0.1, 0.2], "zy": [0.3]}, {"v": [1.0, -1.0], "w": [0.5]}
    res, res_ref = world.step(z, u), ref.step(z, u)
    assert res.goal_available == {"reach": True, "maybe": False}
    pg = res.paths
    for p, g, avail in zip(pg.paths, pg.gradients, pg.available):
        assert avail == (p.goal != "maybe")
        if p.goal == "maybe":
            assert torch.equal(g, torch.zeros_like(g))
    for a in ("v", "w"):
        ap = pg.for_action(a)
        assert ap.available.tolist() == [p.goal != "maybe" for p in ap.paths]
        assert torch.equal(pg.goal_total("maybe", a), torch.zeros(world.actions[a].dim, dtype=F64))
        torch.testing.assert_close(pg.goal_total("reach", a), res_ref.paths.goal_total("reach", a), atol=0, rtol=0)
        assert res_ref.paths.goal_total("maybe", a).abs().max() > 0  # available, it would have a gradient
        # the full-gradient reference agrees: an unavailable goal drives nothing
        assert torch.equal(world.total_gradients()[("maybe", a)], torch.zeros(world.actions[a].dim, dtype=F64))
    gate["open"] = True
    res = world.step(z, u)
    assert res.goal_available["maybe"] and all(res.paths.available)
    assert any(g.abs().max() > 0 for p, g in zip(res.paths.paths, res.paths.gradients) if p.goal == "maybe")


def test_goal_total_is_zero_for_a_goal_that_does_not_reach_the_action_and_rejects_unknown_names():
    # a goal on x only reaches v, not w
    world = Graph().add(
        Action("v", 2), Action("w", 1),
        RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("v", DT), 1e-3),
        RecursiveEstimator("y", 1, ([0.5], [1.0]), Velocity("w", DT), 1e-3),
        Goal("gx", ("x",), lambda b: (b.mean**2).sum()),
        Goal("gy", ("y",), lambda b: (b.mean**2).sum()),
    ).build()
    res = world.step({}, {"v": [1.0, 0.0], "w": [1.0]})
    assert torch.equal(res.paths.goal_total("gx", "w"), torch.zeros(1, dtype=F64))
    torch.testing.assert_close(res.paths.goal_total("gx", "w"), world.total_gradients()[("gx", "w")])
    with pytest.raises(KeyError, match="goal 'nope'"):
        res.paths.goal_total("nope", "v")
    with pytest.raises(KeyError, match="action 'nope'"):
        res.paths.goal_total("gx", "nope")


def test_goal_reading_an_estimator_twice_is_not_counted_twice():
    world = Graph().add(
        Action("v", 2),
        Sensor("zx", 2, 0.1),
        RecursiveEstimator("x", 2, ([0.2, 0.1], [1.0, 1.0]), Velocity("v", DT), 1e-3),
        DirectMeasurement("mx", "x", "zx", 2),
        Goal("g", ("x", "x"), lambda a, b: (a.mean**2).sum() + 3.0 * b.mean.sum()),
    ).build()
    res = world.step({"zx": [0.3, -0.2]}, {"v": [1.0, 2.0]})
    assert [p.trace for p in world.paths] == [("g", "x", "v")]
    torch.testing.assert_close(res.paths.goal_total("g", "v"), world.total_gradients()[("g", "v")], atol=1e-12, rtol=0)


def test_path_gradients_are_the_same_inside_no_grad():
    """A training loop collects rollouts under torch.no_grad(); the graph's gradients must not vanish there."""
    from wtfg.tasks.demo.point_robot import DemoConfig, build_graph

    def gradients(ctx):
        g = build_graph(DemoConfig()).build()
        z = {"robot_position": [0.01, 0.0], "target_range_bearing": [1.2, 0.3]}
        with ctx():
            return g.step(z, {"velocity": [0.0, 0.0]}).paths.for_action("velocity").gradients

    import contextlib

    plain, inside = gradients(contextlib.nullcontext), gradients(torch.no_grad)
    assert plain.abs().max() > 1e-3
    assert torch.allclose(plain, inside)
