"""The Plaza range-only datasets: loading, the driver, the graphs against dead reckoning and batch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from wtfg.tasks.plaza import PlazaDriver, load_plaza, to_mcap
from wtfg.tasks.plaza.experiment import RunConfig, run_plaza
from wtfg.tasks.plaza.graphs import PlazaConfig, initial_beacons

from wtfg.cli import main
from wtfg.drivers import Driver, ReplayDriver


@pytest.fixture(scope="module")
def plaza1():
    return load_plaza("Plaza1")


def test_driver_delivers_every_odometry_step_and_every_range_once_in_time_order(plaza1):
    driver = PlazaDriver(plaza1)
    assert isinstance(driver, Driver)
    frames = [driver.reset()]
    while not driver.done:
        frames.append(driver.step({}))
    assert [f.step for f in frames] == list(range(len(frames)))
    times = np.array([f.time for f in frames])
    assert np.all(np.diff(times) >= 0)
    odo = np.array([f.actions["odometry"] for f in frames if "odometry" in f.actions])
    np.testing.assert_array_equal(odo, plaza1.odometry[:, 1:3])
    ranges = [(f.time, k, float(v[0])) for f in frames for k, v in f.measurements.items()]
    assert len(ranges) == len(plaza1.ranges) == 3529
    assert sorted(r[2] for r in ranges) == sorted(plaza1.ranges[:, 3].tolist())
    assert all(len(f.measurements) + len(f.actions) == 1 for f in frames[1:])  # one event per frame
    assert all(not f.actions for f in frames if f.measurements)  # a range frame carries no motion
    assert len(frames) == 1 + len(plaza1.odometry) + len(plaza1.ranges)


def test_mcap_conversion_replays_identically(plaza1, tmp_path):
    ds = plaza1.prefix(60)
    log = to_mcap(ds, tmp_path / "plaza.mcap")
    replay, original = list(ReplayDriver(log).frames()), list(PlazaDriver(ds).frames())
    assert len(replay) == len(original)
    for a, b in zip(replay, original):
        assert a.step == b.step and a.time == pytest.approx(b.time, abs=1e-12)
        for field in ("measurements", "actions", "ground_truth"):
            assert set(getattr(a, field)) == set(getattr(b, field))
            for k in getattr(a, field):
                np.testing.assert_array_equal(getattr(a, field)[k], getattr(b, field)[k])


def test_slam_initialisation_finds_the_beacons_within_a_few_metres(plaza1):
    est = initial_beacons(plaza1, 50.0)
    errors = {b: np.linalg.norm(est[b] - plaza1.beacons[b]) for b in plaza1.beacons}
    assert max(errors.values()) < 6.0, errors  # measured 1.2–4.6 m (the range bias is ignored)


def test_localisation_recovers_from_a_wrong_start_heading_and_stays_near_batch(plaza1):
    """Dead reckoning from a 0.5 rad heading error drifts away; the ranges pull the estimate back."""
    drp = plaza1.dead_reckoning.copy()
    drp[0, 3] += 0.5
    ds = dataclasses.replace(plaza1, dead_reckoning=drp).prefix(100)
    s = run_plaza(ds, "localisation", bias=True, config=PlazaConfig(start_heading_std=0.5), run=RunConfig(batch=True))
    r = s["rmse"]
    assert r["recursive"] < 0.6 * r["dead_reckoning"], r
    assert r["recursive"] < 3.0 * r["batch"], r
    assert s["frames"] == 1 + len(ds.odometry) + len(ds.ranges)


def test_range_outliers_do_not_break_the_estimate_with_the_huber_model_or_the_gate(plaza1):
    ds = plaza1.prefix(150)
    rng = np.random.default_rng(0)
    ranges = ds.ranges.copy()
    bad = rng.random(len(ranges)) < 0.1
    ranges[bad, 3] += rng.uniform(20.0, 40.0, bad.sum())  # 10 % gross outliers
    dirty = dataclasses.replace(ds, ranges=ranges)
    run = RunConfig(batch=False, log=False)
    clean = run_plaza(ds, "localisation", bias=True, run=run)["rmse"]["recursive"]
    robust = run_plaza(dirty, "localisation", bias=True, run=run)["rmse"]["recursive"]
    gated = run_plaza(dirty, "localisation", bias=True, run=run,
                      config=PlazaConfig(huber=None))["rmse"]["recursive"]
    plain = run_plaza(dirty, "localisation", bias=True, run=run,
                      config=PlazaConfig(huber=None, gate=0.0))["rmse"]["recursive"]
    assert robust < 1.5 * clean + 0.3, (clean, robust)
    assert gated < 1.5 * clean + 0.3, (clean, gated)  # the innovation gate alone also rejects them
    assert plain > 1.5 * robust, (robust, plain)  # without Huber and gate they break it


def test_slam_and_bias_run_and_write_their_outputs(plaza1, tmp_path):
    s = run_plaza(plaza1.prefix(200), "slam", bias=True, out=tmp_path, run=RunConfig(batch=False))
    assert set(s["beacon_error"]) == {str(b) for b in plaza1.beacons}
    assert all(np.isfinite(v) and v < 10 for v in s["beacon_error"].values())
    for k in ("summary", "plot", "log"):
        assert (tmp_path / s["outputs"][k].split("/")[-1]).is_file()
    from wtfg.runlog import RunLogReader

    assert "/beliefs/beacon_0" in RunLogReader(tmp_path / "beliefs.mcap").topics()


def test_truncated_and_corrupt_files_give_a_clear_error(plaza1, tmp_path, capsys):
    raw = open(plaza1.path, "rb").read()
    truncated = tmp_path / "truncated.mat"
    truncated.write_bytes(raw[: len(raw) // 3])
    garbage = tmp_path / "garbage.mat"
    garbage.write_bytes(b"not a mat file at all" * 10)
    for path in (truncated, garbage):
        with pytest.raises(ValueError, match=path.name):
            load_plaza(path)
        assert main(["estimate", "plaza", "--dataset", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert path.name in err and "Traceback" not in err
    import scipy.io

    incomplete = tmp_path / "incomplete.mat"
    scipy.io.savemat(incomplete, {"DR": plaza1.odometry, "TD": plaza1.ranges})
    with pytest.raises(ValueError, match="no 'DRp'"):
        load_plaza(incomplete)
    with pytest.raises(FileNotFoundError, match="no such dataset"):
        load_plaza(tmp_path / "missing.mat")


def _joint_bias_reference(graph, driver, initial):
    """An independent joint batch: poses and the bias in one LM, the biased range as a numpy CustomFactor.

    (Quadratic in the run length through the Python wrapper, so only for short prefixes.)
    """
    import gtsam
    from wtfg.tasks.plaza.batch import _Problem

    from wtfg.components import RecursiveEstimator, Sensor
    from wtfg.interconnection import Interconnection

    problem = _Problem(graph, driver, initial, 50)
    fg = gtsam.NonlinearFactorGraph(problem.fixed)
    B = gtsam.symbol("z", 0)
    mean, cov = graph.of_kind(RecursiveEstimator)["bias"].prior.numpy()
    fg.add(gtsam.PriorFactorVector(B, mean, gtsam.noiseModel.Gaussian.Covariance(cov)))
    values = gtsam.Values(problem.initial_values)
    values.insert(B, mean)

    def error(r, this, v, H):  # e = ‖b − p‖ + β − r on (Pose2, Point2, bias)
        pose, b, beta = v.atPose2(this.keys()[0]), v.atPoint2(this.keys()[1]), v.atVector(this.keys()[2])[0]
        d = np.asarray(b) - np.array([pose.x(), pose.y()])
        rho = np.linalg.norm(d)
        if H is not None:
            c, s = np.cos(pose.theta()), np.sin(pose.theta())
            g = -d / rho
            H[0] = np.array([[g @ [c, s], g @ [-s, c], 0.0]])
            H[1] = (d / rho).reshape(1, 2)
            H[2] = np.ones((1, 1))
        return np.array([rho + beta - r])

    for pose, beacon, r, _, noise in problem.ranges:
        fg.add(gtsam.CustomFactor(noise, [pose, beacon, B], lambda this, v, H, r=r: error(r, this, v, H)))
    assert len(graph.of_kind(Interconnection)) == len(graph.of_kind(Sensor))
    result = gtsam.LevenbergMarquardtOptimizer(fg, values).optimize()
    positions = np.array([[result.atPose2(problem.X(k)).x(), result.atPose2(problem.X(k)).y()]
                          for k in range(problem.frames)])
    return positions, result.atVector(B)[0]


def test_profiled_bias_batch_equals_the_joint_solution(plaza1):
    """The native batch profiles the bias out; a joint LM over poses and bias must land on the same optimum."""
    from wtfg.tasks.plaza.batch import batch_smooth
    from wtfg.tasks.plaza.driver import PlazaDriver
    from wtfg.tasks.plaza.experiment import frame_dead_reckoning
    from wtfg.tasks.plaza.graphs import build_graph

    from wtfg.components import RecursiveEstimator

    ds = plaza1.prefix(80)
    graph = build_graph(ds, "localisation", bias=True)
    driver = PlazaDriver(ds)
    initial = frame_dead_reckoning(driver, graph.of_kind(RecursiveEstimator)["robot"].process)
    native = batch_smooth(graph, driver, initial, bias_tolerance=1e-5)
    positions, bias = _joint_bias_reference(graph, driver, initial)
    assert abs(native.bias - bias) < 1e-3, (native.bias, bias)
    assert np.abs(native.positions - positions).max() < 1e-3


@pytest.mark.slow
def test_full_plaza1_localisation_beats_dead_reckoning_and_is_near_batch(tmp_path):
    """The whole of Plaza1 (measured: recursive 1.13 m, batch 1.01 m, dead reckoning 1.96 m, DRp 20.3 m)."""
    s = run_plaza("Plaza1", "localisation", bias=True, out=tmp_path, run=RunConfig(batch=True))
    r = s["rmse"]
    assert r["recursive"] < 0.1 * r["dataset_DRp"], r
    assert r["recursive"] < 0.75 * r["dead_reckoning"], r
    assert r["recursive"] < 1.5 * r["batch"], r
