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


def _all_frames(driver):
    frames = [driver.reset()]
    while not driver.done:
        frames.append(driver.step({}))
    return frames


def test_driver_delivers_every_odometry_step_and_every_range_once_in_time_order(plaza1):
    driver = PlazaDriver(plaza1, interpolate=False)
    assert isinstance(driver, Driver)
    frames = _all_frames(driver)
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


def test_interpolated_driver_splits_each_reading_at_its_ranges_times(plaza1):
    """A range frame carries the reading's motion from the previous split to its own time; the shares of a
    reading sum to the reading exactly, and a range's share is its part of the reading's period."""
    plain, split = _all_frames(PlazaDriver(plaza1, interpolate=False)), _all_frames(PlazaDriver(plaza1))
    assert [(f.time, set(f.measurements)) for f in plain] == [(f.time, set(f.measurements)) for f in split]
    odo = plaza1.odometry
    t0 = plaza1.start_time
    ends, starts = odo[:, 0] - t0, np.concatenate(([0.0], odo[:-1, 0] - t0))
    totals, shared, last = np.zeros((len(odo), 2)), 0, {}
    reading = 0
    for f in split[1:]:
        if f.measurements and f.actions:
            k = int(np.searchsorted(ends, f.time, side="right"))
            begin = last.get(k, starts[k])
            np.testing.assert_allclose(f.actions["odometry"], odo[k, 1:3] * (f.time - begin) / (ends[k] - starts[k]),
                                       rtol=1e-9, atol=1e-12)
            last[k] = f.time
            totals[k] += f.actions["odometry"]
            shared += 1
        elif not f.measurements:
            totals[reading] += f.actions["odometry"]
            reading += 1
    assert reading == len(odo) and shared > 0.9 * len(plaza1.ranges)
    np.testing.assert_allclose(totals, odo[:, 1:3], rtol=1e-12, atol=1e-12)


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
    assert max(errors.values()) < 6.0, errors  # measured 1.2–4.6 m (the ranges read 7 % long)
    calibrated = initial_beacons(plaza1, 50.0, gain=1.07)
    better = {b: np.linalg.norm(calibrated[b] - plaza1.beacons[b]) for b in plaza1.beacons}
    assert sum(better.values()) < sum(errors.values()), (errors, better)


def test_localisation_recovers_from_a_wrong_start_heading_and_stays_near_batch(plaza1):
    """Dead reckoning from a 0.5 rad heading error drifts away; the ranges pull the estimate back."""
    drp = plaza1.dead_reckoning.copy()
    drp[0, 3] += 0.5
    ds = dataclasses.replace(plaza1, dead_reckoning=drp).prefix(100)
    s = run_plaza(ds, "localisation", config=PlazaConfig(start_heading_std=0.5), run=RunConfig(batch=True))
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
    clean = run_plaza(ds, "localisation", run=run)["rmse"]["recursive"]
    robust = run_plaza(dirty, "localisation", run=run)["rmse"]["recursive"]
    gated = run_plaza(dirty, "localisation", run=run,
                      config=PlazaConfig(huber=None))["rmse"]["recursive"]
    plain = run_plaza(dirty, "localisation", run=run,
                      config=PlazaConfig(huber=None, gate=0.0))["rmse"]["recursive"]
    assert robust < 1.5 * clean + 0.3, (clean, robust)
    assert gated < 1.5 * clean + 0.3, (clean, gated)  # the innovation gate alone also rejects them
    assert plain > 1.5 * robust, (robust, plain)  # without Huber and gate they break it


def test_slam_and_bias_run_and_write_their_outputs(plaza1, tmp_path):
    s = run_plaza(plaza1.prefix(200), "slam", bias=True, out=tmp_path, run=RunConfig(batch=False))
    assert set(s["beacon_error"]) == {str(b) for b in plaza1.beacons}
    assert "scale_estimate" not in s and s["config"]["range_gain"] == 1.07  # SLAM: the known calibration
    # measured 0.36–1.15 m with the known scale; 1.6–4.6 m with the additive offset alone
    assert all(np.isfinite(v) and v < 2.0 for v in s["beacon_error"].values()), s["beacon_error"]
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


def _joint_reference(graph, driver, initial):
    """An independent joint batch: poses and the range calibration (scale, bias: those the graph estimates) in
    one LM, the calibrated range ``k ρ + β − r`` as a numpy CustomFactor.

    (Quadratic in the run length through the Python wrapper, so only for short prefixes.)
    """
    import gtsam
    from wtfg.tasks.plaza.batch import _Problem

    from wtfg.components import RecursiveEstimator, Sensor
    from wtfg.interconnection import Interconnection

    problem = _Problem(graph, driver, initial, 50)
    fg = problem.motion()
    values = gtsam.Values(problem.initial_values)
    estimators = graph.of_kind(RecursiveEstimator)
    keys = {n: gtsam.symbol("z", i) for i, n in enumerate(n for n in ("scale", "bias") if n in estimators)}
    for n, key in keys.items():
        mean, cov = estimators[n].prior.numpy()
        fg.add(gtsam.PriorFactorVector(key, mean, gtsam.noiseModel.Gaussian.Covariance(cov)))
        values.insert(key, mean)

    def error(r, gain, this, v, H):  # e = k‖b − p‖ + β − r on (Pose2, Point2[, scale][, bias])
        pose, b = v.atPose2(this.keys()[0]), v.atPoint2(this.keys()[1])
        cal = dict(zip(keys, (v.atVector(k)[0] for k in this.keys()[2:])))
        k, beta = cal.get("scale", gain), cal.get("bias", 0.0)
        d = np.asarray(b) - np.array([pose.x(), pose.y()])
        rho = np.linalg.norm(d)
        if H is not None:
            c, s = np.cos(pose.theta()), np.sin(pose.theta())
            g = -k * d / rho
            H[0] = np.array([[g @ [c, s], g @ [-s, c], 0.0]])
            H[1] = (k * d / rho).reshape(1, 2)
            for i, n in enumerate(keys):
                H[2 + i] = np.array([[rho if n == "scale" else 1.0]])
        return np.array([k * rho + beta - r])

    for pose, beacon, r, _, gain, std, robust in problem.ranges:
        noise = gtsam.noiseModel.Isotropic.Sigma(1, std)
        if robust is not None:
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(float(robust)), noise)
        fg.add(gtsam.CustomFactor(noise, [pose, beacon, *keys.values()],
                                  lambda this, v, H, r=r, gain=gain: error(r, gain, this, v, H)))
    assert len(graph.of_kind(Interconnection)) == len(graph.of_kind(Sensor))
    result = gtsam.LevenbergMarquardtOptimizer(fg, values).optimize()
    positions = np.array([[result.atPose2(problem.X(k)).x(), result.atPose2(problem.X(k)).y()]
                          for k in range(problem.frames)])
    return positions, {n: result.atVector(k)[0] for n, k in keys.items()}


@pytest.mark.parametrize("calibration", [("bias",), ("scale",), ("scale", "bias")], ids="+".join)
def test_profiled_calibration_batch_equals_the_joint_solution(plaza1, calibration):
    """The native batch profiles the range scale and bias out; a joint LM over poses and calibration must land
    on the same optimum."""
    from wtfg.tasks.plaza.batch import batch_smooth
    from wtfg.tasks.plaza.driver import PlazaDriver
    from wtfg.tasks.plaza.experiment import frame_dead_reckoning
    from wtfg.tasks.plaza.graphs import build_graph

    from wtfg.components import RecursiveEstimator

    ds = plaza1.prefix(80)
    graph = build_graph(ds, "localisation", bias="bias" in calibration, scale="scale" in calibration,
                        config=PlazaConfig(range_std=1.0, heading_drift=False))
    driver = PlazaDriver(ds)
    initial = frame_dead_reckoning(driver, graph.of_kind(RecursiveEstimator)["robot"].process)
    native = batch_smooth(graph, driver, initial, bias_tolerance=1e-5, scale_tolerance=1e-6)
    positions, reference = _joint_reference(graph, driver, initial)
    found = {"bias": native.bias, "scale": native.scale}
    for n in calibration:
        assert abs(found[n] - reference[n]) < (1e-3 if n == "bias" else 1e-4), (n, found[n], reference[n])
    assert np.abs(native.positions - positions).max() < 1e-3


def test_heading_drift_injected_into_the_odometry_is_recovered_by_both_estimators(plaza1):
    """Turning the odometry's headings by ``-c`` per metre adds ``c`` to the robot's true heading drift: the
    recursive estimate of the drift and the batch's profiled one must move by ``c``, and agree."""
    from wtfg.tasks.plaza.batch import batch_smooth
    from wtfg.tasks.plaza.experiment import frame_dead_reckoning
    from wtfg.tasks.plaza.graphs import build_graph

    from wtfg.components import RecursiveEstimator

    c = 0.004
    ds = plaza1.prefix(150)
    odo = ds.odometry.copy()
    odo[:, 2] -= c * odo[:, 1]
    turned = dataclasses.replace(ds, odometry=odo)
    found = {}
    for name, data in (("plain", ds), ("turned", turned)):
        s = run_plaza(data, "localisation", run=RunConfig(batch=False, log=False))
        graph, driver = build_graph(data, "localisation"), PlazaDriver(data)
        initial = frame_dead_reckoning(driver, graph.of_kind(RecursiveEstimator)["robot"].process)
        found[name] = (s["heading_drift_estimate"], batch_smooth(graph, driver, initial).drift)
    recursive, batch = (found["turned"][i] - found["plain"][i] for i in range(2))
    assert abs(batch - c) < 0.15 * c, found  # measured 0.915 c (150 s: the prior 0 ± 5 mrad/m still pulls)
    assert abs(recursive - batch) < 0.05 * c, found  # measured 0.001 c apart


@pytest.mark.slow
def test_full_plaza1_localisation_is_near_batch_and_consistent(tmp_path):
    """The whole of Plaza1 with the scale estimator (measured: recursive 0.340 m, smoothed track 0.281 m, batch
    0.252 m, dead reckoning 1.96 m, DRp 20.3 m; NEES 1.95 in its band [1.69, 2.34])."""
    s = run_plaza("Plaza1", "localisation", out=tmp_path, run=RunConfig(batch=True))
    r = s["rmse"]
    assert r["recursive"] < 0.1 * r["dataset_DRp"], r
    assert r["recursive"] < 0.25 * r["dead_reckoning"], r
    assert r["recursive"] < 1.5 * r["batch"], r
    assert s["smoothed"]["rmse"] < 1.5 * r["batch"], (s["smoothed"], r)
    assert s["nees"]["mean_inside"], s["nees"]
    assert abs(s["scale_estimate"] - 1.07) < 0.005, s["scale_estimate"]


@pytest.mark.slow
def test_full_plaza2_localisation_is_consistent_and_beats_the_additive_bias_model(tmp_path):
    """Plaza2 (measured: 0.407 m against the additive bias's 1.05 m; NEES 2.21 in its band [1.70, 2.33];
    batch 0.252 m, ratio 1.61: ≤ 1.5× the batch holds for the smoothed track, 0.303 m, not the filter)."""
    s = run_plaza("Plaza2", "localisation", run=RunConfig(batch=True, log=False))
    old = run_plaza("Plaza2", "localisation", scale=False, bias=True,
                    config=PlazaConfig(range_std=3.0, distance_scale=0.05, drift=0.01, heading_drift=False,
                                       range_gain=1.0),
                    run=RunConfig(batch=False, log=False, interpolate=False))
    assert s["rmse"]["recursive"] < 0.5 * old["rmse"]["recursive"], (s["rmse"], old["rmse"])
    assert s["rmse"]["recursive"] < 1.8 * s["rmse"]["batch"], s["rmse"]
    assert s["smoothed"]["rmse"] < 1.5 * s["rmse"]["batch"], (s["smoothed"], s["rmse"])
    assert s["nees"]["mean_inside"], s["nees"]
    assert abs(s["heading_drift_estimate"] - s["batch"]["heading_drift"]) < 3e-4, s
