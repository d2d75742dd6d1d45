"""Estimation you can trust: innovation gating, all-or-nothing steps and validation at construction."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from wtfg.factors import DirectMeasurement, RangeBearing2D, Velocity

from wtfg import Action, Goal, Graph, RecursiveEstimator, Sensor
from wtfg.graph import REACQUIRE
from wtfg.interconnection import FunctionInterconnection

TARGET = np.array([1.2 * np.cos(0.3), 1.2 * np.sin(0.3)])


def _tour(gate=0.999, *goals):
    """The README tour graph with ``gate`` on both readings (and any extra ``goals``)."""
    return Graph().add(
        Action("velocity", 2, low=-1.0, high=1.0),
        Sensor("gps", 2, noise=0.05**2),
        Sensor("sighting", 2, noise=[0.05**2, 0.05**2]),
        RecursiveEstimator("robot", 2, prior=([0, 0], [0.01, 0.01]), process=Velocity("velocity", dt=0.05),
                           process_noise=4e-4),
        RecursiveEstimator("target", 2, prior=([0.5, 0], [4.0, 4.0]), process_noise=1e-8),
        DirectMeasurement("gps_fix", "robot", "gps", 2, gate=gate),
        RangeBearing2D("seen", "target", "robot", "sighting", updates=("target",), gate=gate),
        Goal("reach", ("robot", "target"), lambda r, t: 0.5 * ((t.mean - r.mean) ** 2).sum()),
        *goals,
    ).build()


def _readings(rng):
    """Readings of a robot at rest at the origin that sees the target at ``TARGET``."""
    return {"gps": rng.normal(0, 0.05, 2),
            "sighting": [np.linalg.norm(TARGET) + rng.normal(0, 0.05), np.arctan2(TARGET[1], TARGET[0])
                         + rng.normal(0, 0.05)]}


def _within_3_sigma(belief, truth) -> bool:
    d = belief.mean.numpy() - np.asarray(truth, float)
    return bool(d @ np.linalg.solve(belief.cov.numpy(), d) <= 9.0 * len(d))


@pytest.mark.parametrize("sensor", ["gps", "sighting"])
def test_a_1e6_outlier_in_any_tour_sensor_is_rejected_and_the_estimates_stay_near_the_truth(sensor):
    g, rng = _tour(), np.random.default_rng(0)
    warned = []
    for k in range(30):
        z = _readings(rng)
        if k in (10, 20):
            z[sensor] = [1e6, 1e6]
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            r = g.step(z, {"velocity": [0.0, 0.0]})
        warned += [str(m.message) for m in w]
        ic = "gps_fix" if sensor == "gps" else "seen"
        assert (ic in r.rejected) == (k in (10, 20)), (k, r.rejected)
        if k >= 10:
            assert _within_3_sigma(r.beliefs["robot"], [0, 0]) and _within_3_sigma(r.beliefs["target"], TARGET), k
    assert g.rejections[ic] == 2
    assert len(warned) == 1 and f"interconnection '{ic}' (sensor {sensor})" in warned[0]  # once per interconnection


def test_without_the_gate_the_same_outlier_ruins_the_estimate():
    g, rng = _tour(gate=None), np.random.default_rng(0)
    for k in range(12):
        z = _readings(rng)
        if k == 10:
            z["gps"] = [1e6, 1e6]
        r = g.step(z, {"velocity": [0.0, 0.0]})
    assert not _within_3_sigma(r.beliefs["robot"], [0, 0]) and r.rejected == ()


def test_a_far_off_estimator_with_a_broad_prior_is_not_starved():
    g = Graph().add(Sensor("z", 2, 0.01), RecursiveEstimator("x", 2, ([0.0, 0.0], [100.0, 100.0]), process_noise=1e-6),
                    DirectMeasurement("fix", "x", "z", 2)).build()
    r = g.step({"z": [25.0, -20.0]})  # 32 m away, but the prior says it may be: ε = 1025/100 ≈ 10 < 13.8
    assert r.rejected == () and np.allclose(r.beliefs["x"].mean.numpy(), [25.0, -20.0], atol=0.01)


def test_after_reacquire_rejections_in_a_row_the_next_reading_is_accepted():
    g = Graph().add(Sensor("z", 2, 0.01), RecursiveEstimator("x", 2, ([0.0, 0.0], [0.01, 0.01]), process_noise=1e-6),
                    DirectMeasurement("fix", "x", "z", 2)).build()
    g.step({"z": [0.0, 0.0]})
    with pytest.warns(UserWarning) as caught:
        results = [g.step({"z": [5.0, 5.0]}) for _ in range(REACQUIRE + 1)]  # the quantity really moved
    assert [r.rejected for r in results] == [("fix",)] * REACQUIRE + [()]
    assert any("to re-acquire" in str(w.message) for w in caught)
    assert float(results[-1].beliefs["x"].mean[0]) > 1.0


@pytest.mark.parametrize("sensor, error, says", [
    ("sighting", FloatingPointError, ("goal 'reach'", "'sighting': [1e+300", "the step was undone")),
    ("gps", "EstimationError", ("estimator 'target'", "interconnection 'seen'", "'robot': [")),
])
def test_a_1e300_reading_gives_a_clear_error_and_leaves_the_graph_as_it_was(sensor, error, says):
    from wtfg.estimation import EstimationError

    error = EstimationError if error == "EstimationError" else error
    g, rng = _tour(gate=None), np.random.default_rng(1)
    for _ in range(3):
        g.step(_readings(rng), {"velocity": [0.1, 0.0]})
    before, count = g.beliefs, g.step_count
    z = _readings(rng)
    z[sensor] = [1e300, 0.0]
    with pytest.raises(error) as err:
        g.step(z, {"velocity": [0.1, 0.0]})
    msg = str(err.value)
    assert all(s in msg for s in says), msg
    assert g.step_count == count and all(torch.equal(g.beliefs[n].mean, before[n].mean) for n in before)
    r = g.step(_readings(rng), {"velocity": [0.1, 0.0]})  # still steppable, from the previous beliefs
    assert r.step == count + 1 and _within_3_sigma(r.beliefs["target"], TARGET)


def test_the_gate_passes_a_broken_factor_to_the_estimator_that_names_it():
    from wtfg.estimation import EstimationError

    g = Graph().add(Sensor("z", 2, 0.1), RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0])),
                    FunctionInterconnection("broken", ("x", "z"), 2, lambda x, z: x - z + float("nan"))).build()
    with pytest.raises(EstimationError, match="interconnection 'broken'"):
        g.step({"z": [0.0, 0.0]})


def test_rejections_are_logged_at_diagnostics(tmp_path):
    from wtfg.drivers import Frame
    from wtfg.loop import log_step
    from wtfg.runlog import RunLogReader, RunLogWriter

    g, rng = _tour(), np.random.default_rng(0)
    with RunLogWriter(tmp_path / "run.mcap") as writer:
        for k in range(3):
            z = _readings(rng)
            if k == 2:
                z["gps"] = [1e6, 1e6]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = g.step(z, {"velocity": [0.0, 0.0]})
            log_step(writer, Frame(k, 0.05 * k, z, {"velocity": np.zeros(2)}, {}), r)
    msgs = [m for m in RunLogReader(tmp_path / "run.mcap").messages(topics=["/diagnostics"]) if m[2]["rejected"]]
    assert len(msgs) == 1 and msgs[0][2]["rejected"] == ["gps_fix"] and msgs[0][1] == 2


@pytest.mark.parametrize("make, match", [
    (lambda: RecursiveEstimator("x", 2, ([float("nan"), 0.0], [1.0, 1.0])), "estimator 'x': prior mean"),
    (lambda: RecursiveEstimator("x", 0, ([], [])), "estimator 'x': dim must be a positive integer"),
    (lambda: RecursiveEstimator("x", -1, ([0.0], [1.0])), "estimator 'x': dim must be a positive integer"),
    (lambda: Sensor("z", 2, 0.0), "sensor 'z': noise must be positive definite"),
    (lambda: Sensor("z", 0), "sensor 'z': dim must be a positive integer"),
    (lambda: Action("v", -1), "action 'v': dim must be a positive integer"),
    (lambda: Action("v", 2, low=float("nan")), "action 'v': low bound"),
    (lambda: DirectMeasurement("m", "x", "z", 0), "interconnection 'm': dim must be a positive integer"),
    (lambda: DirectMeasurement("m", "x", "z", 2, gate=1.5), "interconnection 'm': gate"),
    (lambda: Goal("g", (), lambda: 0.0), "goal 'g' reads no estimator"),
])
def test_bad_components_are_refused_at_construction_naming_the_component(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_an_exact_sensor_is_allowed_and_never_gated():
    g = Graph().add(Sensor("mask", 2, exact=True), Sensor("z", 2, 0.01),
                    RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0])),
                    FunctionInterconnection("masked", ("x", "mask", "z"), 2, lambda x, m, z: m * (x - z),
                                            noise=1e-3)).build()
    assert g.sensors["mask"].cov.abs().sum() == 0
    assert "masked" in g._gated  # it also reads a real reading
    assert Graph().add(Sensor("m", 1, exact=True), RecursiveEstimator("y", 1, ([0.0], [1.0])),
                       FunctionInterconnection("only_exact", ("y", "m"), 1, lambda y, m: y - m,
                                               noise=0.1)).build()._gated == {}


def test_a_1e6_outlier_in_any_sensor_of_the_search_graph_is_rejected():
    """Replay a recorded AICON run with one reading replaced by 1e6: the gated interconnections that read it
    reject it (a grid block whose cells were not seen reads nothing of it), and every estimate stays within
    3σ of the clean replay's."""
    pytest.importorskip("pymunk")
    from wtfg.episodes import play
    from wtfg.task import get_task

    task = get_task("search")
    eps = task.episodes(task.smoke_configs())
    ep = play(eps, "aicon", 3)
    frames = ep.rollout.frames[:25]
    graph = eps.graph(3)

    def replay(k=None, sensor=None):
        graph.reset()
        out = None
        for f in frames:
            z = dict(f.measurements)
            if f.step == k:
                z[sensor] = np.full(graph.sensors[sensor].dim, 1e6)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = graph.step(z, f.actions, gradients=False)
            if f.step == k:
                out = r
        return out, r

    clean = replay()[1]
    readers = {s: [n for n in graph._gated if s in graph.structure.interconnections[n].inputs] for s in graph.sensors}
    checked = 0
    for sensor, ics in readers.items():
        if not ics or graph.sensors[sensor].exact:
            continue  # an exact input (the grid's mask) is no reading
        k = next((f.step for f in frames[5:] if f.measurements.get(sensor) is not None), None)
        if k is None:
            continue  # not read in these steps (a target not yet sighted)
        hit, last = replay(k, sensor)
        assert set(ics) & set(hit.rejected), (sensor, ics, hit.rejected)
        for n, b in last.beliefs.items():
            d = (b.mean - clean.beliefs[n].mean).numpy()
            assert d @ np.linalg.solve(clean.beliefs[n].cov.numpy(), d) <= 9.0 * len(d), (sensor, n)
        checked += 1
    assert checked >= 3, readers  # the drone's and the ground robot's position fixes, the map readings
    eps.close()


def test_a_goal_on_a_covariance_no_action_moves_has_zero_paths_when_its_reading_is_rejected():
    """With the reading gated out, the estimator's twin is the bare prediction, whose covariance no action moves."""
    g = Graph().add(Action("v", 2), Sensor("z", 2, 0.01),
                    RecursiveEstimator("x", 2, ([0.0, 0.0], [0.01, 0.01]), Velocity("v", 0.1), process_noise=1e-4),
                    DirectMeasurement("fix", "x", "z", 2),
                    Goal("know", ("x",), lambda b: torch.trace(b.cov))).build()
    g.step({"z": [0.0, 0.0]}, {"v": [0.1, 0.0]})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = g.step({"z": [50.0, 50.0]}, {"v": [0.1, 0.0]})
    assert r.rejected == ("fix",)
    assert torch.equal(r.paths.goal_total("know", "v"), torch.zeros(2, dtype=torch.float64))
