"""NEES and NIS of the GTSAM estimators against a textbook Kalman filter and their chi-square bounds."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import chi2
from wtfg.factors import DirectMeasurement, Velocity

from wtfg.components import Action, ProcessModel, RecursiveEstimator, Sensor
from wtfg.consistency import (
    Setting,
    autocorrelation_time,
    chi_square_check,
    consistency_table,
    evaluate_run,
    nees,
    nees_stats,
    perturb_frames,
    run_level_nees,
    scaled_sensor_noise,
)
from wtfg.drivers import Frame
from wtfg.graph import Graph

DT, SIGMA_Z, SIGMA_A = 0.1, 0.2, 0.5
F = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
G = np.vstack([0.5 * DT**2 * np.eye(2), DT * np.eye(2)])  # acceleration command
Q = SIGMA_A**2 * G @ G.T + 1e-6 * np.eye(4)
H = np.hstack([np.eye(2), np.zeros((2, 2))])
R = SIGMA_Z**2 * np.eye(2)
M0, P0 = np.array([0.0, 0.0, 0.5, 0.0]), np.diag([1.0, 1.0, 0.25, 0.25])


class ConstantVelocity(ProcessModel):
    """``x' = F x + G a``: position and velocity driven by an acceleration command."""

    def __init__(self):
        super().__init__(("accel",))

    def predict(self, x, a):
        return x @ torch.as_tensor(F).T + a @ torch.as_tensor(G).T


def linear_graph(gate: float | None = None) -> Graph:
    return Graph().add(
        Action("accel", 2),
        Sensor("position", 2, SIGMA_Z**2),
        RecursiveEstimator("x", 4, (M0, P0), ConstantVelocity(), process_noise=Q, lag=3),
        # no gate: compared with the textbook KF, which uses every reading (a 0.999 gate drops 1 in 1000)
        DirectMeasurement("position_fix", "x", "position", indices=(0, 1), gate=gate),
    )


def simulate(seed: int, steps: int) -> list[Frame]:
    """Truth drawn from the model itself; frame 0 carries no action (the graph applies zero)."""
    rng = np.random.default_rng(seed)
    x = rng.multivariate_normal(M0, P0)
    frames = []
    for t in range(steps):
        a = np.zeros(2) if t == 0 else np.array([np.sin(0.1 * t), np.cos(0.07 * t)])
        x = F @ x + G @ a + rng.multivariate_normal(np.zeros(4), Q)
        z = H @ x + rng.normal(0.0, SIGMA_Z, 2)
        frames.append(Frame(t, t * DT, {"position": z}, {"accel": a} if t else {}, {"x": x.copy()}))
    return frames


def textbook_kf(frames: list[Frame], r_assumed: np.ndarray = R):
    """Predict, then update if the position arrived: per-step NEES and per-measurement NIS."""
    m, P = M0.copy(), P0.copy()
    nees_out, nis_out = [], []
    for f in frames:
        a = np.asarray(f.actions.get("accel", np.zeros(2)))
        m, P = F @ m + G @ a, F @ P @ F.T + Q
        if "position" in f.measurements:
            nu = f.measurements["position"] - H @ m
            S = H @ P @ H.T + r_assumed
            K = P @ H.T @ np.linalg.inv(S)
            nis_out.append((f.step, float(nu @ np.linalg.solve(S, nu))))
            m, P = m + K @ nu, (np.eye(4) - K @ H) @ P
        e = m - f.ground_truth["x"]
        nees_out.append(float(e @ np.linalg.solve(P, e)))
    return np.array(nees_out), nis_out


def truth(frame):
    return {"x": frame.ground_truth["x"]}


@pytest.fixture(scope="module")
def world():
    return linear_graph().build()


def test_nees_and_nis_equal_the_textbook_kalman_filter(world):
    frames = simulate(0, 60)
    trace = evaluate_run(world, frames, truth)
    ref_nees, ref_nis = textbook_kf(frames)
    np.testing.assert_allclose(trace.nees["x"], ref_nees, rtol=1e-8, atol=1e-8)
    assert [i.step for i in trace.innovations] == [s for s, _ in ref_nis]
    np.testing.assert_allclose([i.nis for i in trace.innovations], [q for _, q in ref_nis], rtol=1e-8, atol=1e-8)
    assert all(i.sensors == ("position",) and i.dim == 2 for i in trace.innovations)


def test_dropout_leaves_no_nis_term_where_the_measurement_is_missing(world):
    frames = perturb_frames(simulate(1, 80), {"position": SIGMA_Z}, Setting(1.0, 0.5), seed=3)
    present = [f.step for f in frames if "position" in f.measurements]
    assert 20 < len(present) < 60  # about half were dropped
    trace = evaluate_run(world, frames, truth)
    ref_nees, ref_nis = textbook_kf(frames)
    assert [i.step for i in trace.innovations] == present == [s for s, _ in ref_nis]
    np.testing.assert_allclose([i.nis for i in trace.innovations], [q for _, q in ref_nis], rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(trace.nees["x"], ref_nees, rtol=1e-8, atol=1e-8)
    assert len(trace.nees["x"]) == len(frames)  # the NEES is still taken at every step


def test_rejected_readings_count_in_the_nis_as_the_textbook_gated_filter_computes_them():
    """With the gate on and two outliers, every reading's innovation is recorded — the two the gate rejected
    flagged — and equals a textbook Kalman filter that skips a reading beyond the χ² 0.999 quantile."""
    gated = linear_graph(gate=0.999).build()
    frames = [Frame(f.step, f.time, {"position": f.measurements["position"] + (5.0 if f.step in (20, 41) else 0.0)},
                    f.actions, f.ground_truth) for f in simulate(4, 60)]
    trace = evaluate_run(gated, frames, truth)
    limit = chi2.ppf(0.999, 2)
    m, P, ref = M0.copy(), P0.copy(), []
    for f in frames:
        a = np.asarray(f.actions.get("accel", np.zeros(2)))
        m, P = F @ m + G @ a, F @ P @ F.T + Q
        nu = f.measurements["position"] - H @ m
        S = H @ P @ H.T + R
        q = float(nu @ np.linalg.solve(S, nu))
        ref.append((f.step, q, q > limit))
        if q <= limit:
            K = P @ H.T @ np.linalg.inv(S)
            m, P = m + K @ nu, (np.eye(4) - K @ H) @ P
    got = sorted((i.step, i.nis, i.rejected) for i in trace.innovations)
    assert [(s, r) for s, _, r in got] == [(s, r) for s, _, r in ref]
    assert [s for s, _, r in got if r] == [20, 41]
    np.testing.assert_allclose([q for _, q, _ in got], [q for _, q, _ in ref], rtol=1e-8)
    assert "step" not in gated.__dict__  # the recorder took its tap off the graph


def test_perturbation_scales_the_noise_with_common_random_numbers():
    frames = simulate(2, 400)
    clean = np.array([f.measurements["position"] for f in frames])
    noisy = perturb_frames(frames, {"position": SIGMA_Z}, Setting(3.0), seed=5)
    extra = np.array([f.measurements["position"] for f in noisy]) - clean
    assert np.std(extra) == pytest.approx(np.sqrt(8.0) * SIGMA_Z, rel=0.1)  # 3² σ² in all
    a = {f.step for f in perturb_frames(frames, {"position": SIGMA_Z}, Setting(1.0, 0.3), seed=5)
         if "position" in f.measurements}
    b = {f.step for f in perturb_frames(frames, {"position": SIGMA_Z}, Setting(1.0, 0.6), seed=5)
         if "position" in f.measurements}
    assert b < a  # a higher dropout drops a superset
    with pytest.raises(ValueError, match="noise_scale must be >= 1"):
        Setting(0.5)


def _ideal(frame: Frame) -> dict:
    return {"position": H @ frame.ground_truth["x"]}


def test_fresh_noise_replicates_draw_new_readings_around_the_truth():
    frames = simulate(2, 400)
    recorded = np.array([f.measurements["position"] - _ideal(f)["position"] for f in frames])
    draws = []
    for seed in (1, 2):
        fresh = perturb_frames(frames, {"position": SIGMA_Z}, Setting(2.0), seed=seed, ideal=_ideal)
        draws.append(np.array([f.measurements["position"] - _ideal(f)["position"] for f in fresh]))
    assert np.std(draws[0]) == pytest.approx(2.0 * SIGMA_Z, rel=0.1)  # k σ, not on top of the recorded noise
    assert abs(np.corrcoef(draws[0].ravel(), recorded.ravel())[0, 1]) < 0.1
    assert abs(np.corrcoef(draws[0].ravel(), draws[1].ravel())[0, 1]) < 0.1
    with pytest.raises(ValueError, match="replicates > 1 needs ideal"):
        consistency_table(linear_graph(), [frames], truth, {"position": SIGMA_Z}, [Setting()], replicates=2)


def test_run_level_nees_interval_holds_for_the_true_noise_and_rejects_understated_noise():
    """Runs are the independent units: the interval of the mean NEES over 40 Monte-Carlo runs contains 4 (the
    state's dimension) for the true noise, and not when the graph assumes half the sensor noise std."""
    frames = [simulate(100 + k, 40) for k in range(40)]
    for scale, inside in ((1.0, True), (0.5, False)):
        world = scaled_sensor_noise(linear_graph(), {"position": scale}).build()
        row = run_level_nees([evaluate_run(world, f, truth) for f in frames], "x")
        assert row["nees_mc_runs"] == 40 and row["nees_mc_low"] < 4.0 < row["nees_mc_high"]
        assert row["nees_mc_inside"] is inside, (scale, row)


def test_chi_square_check_interval_is_that_of_the_sum():
    check = chi_square_check([1.0, 3.0, 2.0, 2.0], 2)
    assert check.mean == 2.0 and check.expected == 2.0 and check.count == 4
    assert check.bounds == pytest.approx((chi2.ppf(0.025, 8) / 4, chi2.ppf(0.975, 8) / 4))
    assert check.fraction_inside_95 == 1.0 and check.inside
    assert not chi_square_check([], 2).inside


def test_nees_stats_are_the_plaza_summary():
    rng = np.random.default_rng(0)
    covs = np.array([np.diag(rng.uniform(0.5, 2.0, 2)) for _ in range(500)])
    err = np.array([rng.multivariate_normal(np.zeros(2), c) for c in covs])
    s = nees_stats(err, covs)
    np.testing.assert_allclose(s["mean"], nees(err, covs).mean())
    assert s["bounds_95"] == pytest.approx([chi2.ppf(0.025, 2), chi2.ppf(0.975, 2)])
    assert 0.9 < s["fraction_inside_95"] < 0.98 and 1.7 < s["mean"] < 2.3


def test_autocorrelation_time_of_an_ar1_series_is_its_closed_form():
    """AR(1) ``x_t = φ x_{t-1} + w``: ``ρ_k = φ^k``, so ``τ = (1 + φ) / (1 − φ)`` (19 at φ = 0.9)."""
    rng = np.random.default_rng(3)
    for phi in (0.0, 0.5, 0.9):
        x = np.zeros(200_000)
        w = rng.normal(size=x.size)
        for t in range(1, x.size):
            x[t] = phi * x[t - 1] + w[t]
        expected = (1 + phi) / (1 - phi)
        assert autocorrelation_time(x) == pytest.approx(expected, rel=0.08), phi
    assert autocorrelation_time(np.ones(10)) == 1.0
    with pytest.raises(ValueError, match="finite"):
        autocorrelation_time([1.0, np.nan, 2.0])


def test_the_nees_band_of_one_correlated_run_covers_a_consistent_estimator():
    """Errors that persist (AR(1), φ = 0.98, stationary covariance reported): the time-average interval of
    independent terms rejects most consistent runs; the effective-sample band accepts about 95 %, and
    rejects an estimator that reports half its error variance."""
    rng = np.random.default_rng(4)
    phi, n, runs = 0.98, 4000, 60
    cov = np.broadcast_to(np.eye(2), (n, 2, 2))
    inside, naive, halved = 0, 0, 0
    for _ in range(runs):
        e = np.zeros((n, 2))
        e[0] = rng.normal(size=2)
        w = rng.normal(size=(n, 2)) * np.sqrt(1 - phi**2)
        for t in range(1, n):
            e[t] = phi * e[t - 1] + w[t]
        s = nees_stats(e, cov)
        inside += s["mean_inside"]
        naive += chi_square_check(nees(e, cov), 2).inside
        halved += nees_stats(e, 0.5 * cov)["mean_inside"]
    assert inside / runs > 0.85, inside
    assert naive / runs < 0.5, naive
    assert halved / runs < 0.2, halved


@pytest.fixture(scope="module")
def table():
    runs = [simulate(100 + k, 100) for k in range(6)]
    settings = [Setting(1.0), Setting(1.0, 0.5), Setting(3.0, 0.0, 1.0), Setting(3.0)]
    rows = consistency_table(linear_graph(), runs, truth, {"position": SIGMA_Z}, settings, seed=0)
    return {(r["noise_scale"], r["assumed_scale"], r["dropout"]): r for r in rows}


@pytest.mark.slow
def test_true_noise_is_consistent_and_three_times_understated_noise_is_not(table):
    """Constant-velocity model, 6 runs of 100 steps. These are 95 % tests: on the textbook filter
    (numpy, same perturbations) a consistent filter passes all of them in 88 of 100 seeds; the 3x
    under-stated noise fails them in every seed."""
    for key in ((1.0, 1.0, 0.0), (1.0, 1.0, 0.5), (3.0, 3.0, 0.0)):  # correctly specified
        r = table[key]
        assert r["nis_inside"], r  # innovations are white: the time-averaged interval holds
        assert 0.9 < r["nis_fraction_95"] and 0.9 < r["nees_fraction_95"], r
        assert r["nees_runs_fraction_95"] > 0.85, r  # the run-averaged (Monte-Carlo) NEES
        assert 3.0 < r["nees_mean"] < 5.0, r  # near 4 = dim; its time-average interval is too narrow here
    bad = table[(3.0, 1.0, 0.0)]  # the data carry 3σ, the graph assumes σ
    assert bad["nis_mean"] > bad["nis_high"] and bad["nees_mean"] > bad["nees_high"], bad
    assert bad["nis_fraction_95"] < 0.6 and bad["nees_runs_fraction_95"] < 0.2, bad
    assert table[(1.0, 1.0, 0.5)]["measurements"] < table[(1.0, 1.0, 0.0)]["measurements"] == 600
    assert table[(3.0, 3.0, 0.0)]["rmse"] > table[(1.0, 1.0, 0.0)]["rmse"]


def random_walk_graph() -> Graph:
    """A commanded 2-D random walk measured directly; process variance 11 times the sensor variance, so the gain
    is 0.92 and successive errors are nearly independent (the time-averaged NEES interval holds)."""
    return Graph().add(
        Action("v", 2),
        Sensor("position", 2, 0.3**2),
        RecursiveEstimator("p", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("v", DT), process_noise=1.0),
        DirectMeasurement("position_fix", "p", "position", 2),
    )


def test_time_averaged_nees_and_nis_inside_their_intervals_with_the_true_noise_and_outside_understated():
    rng = np.random.default_rng(7)
    frames, p = [], rng.normal(0.0, 1.0, 2)
    for t in range(300):
        v = np.zeros(2) if t == 0 else np.array([np.cos(0.05 * t), 1.0])
        p = p + DT * v + rng.normal(0.0, 1.0, 2)
        frames.append(Frame(t, t * DT, {"position": p + rng.normal(0.0, 0.3, 2)}, {"v": v} if t else {}, {"p": p}))
    rows = consistency_table(random_walk_graph(), [frames], lambda f: {"p": f.ground_truth["p"]},
                             {"position": 0.3}, [Setting(1.0), Setting(3.0, 0.0, 1.0)], seed=0)
    good, bad = rows
    assert good["nees_inside"] and good["nis_inside"], good
    assert not bad["nees_inside"] and not bad["nis_inside"], bad
    assert bad["nees_mean"] > bad["nees_high"] and bad["nis_mean"] > bad["nis_high"], bad


def test_scaled_sensor_noise_keeps_the_rest_and_names_unknown_sensors():
    g = scaled_sensor_noise(linear_graph(), {"position": 3.0})
    np.testing.assert_allclose(g["position"].cov.numpy(), 9 * R)
    assert g.build().order == ("x",)
    with pytest.raises(ValueError, match="not sensors of the graph"):
        scaled_sensor_noise(linear_graph(), {"lidar": 2.0})


@pytest.fixture(scope="module")
def search_logs(tmp_path_factory):
    from wtfg.tasks.search.consistency import record_runs
    from wtfg.tasks.search.env import SearchConfig

    torch.set_num_threads(1)
    return record_runs(tmp_path_factory.mktemp("search"), episodes=1, env=SearchConfig(max_steps=25))


def test_search_replay_through_the_subgraph_gives_the_logged_beliefs(search_logs):
    from wtfg.tasks.search.consistency import estimator_groups, load_runs, search_truth

    from wtfg.consistency import estimation_subgraph
    from wtfg.runlog import RunLogReader

    graph, names, _, runs = load_runs(search_logs[0].parent)
    checked = list(estimator_groups(names))
    sub = estimation_subgraph(graph, checked)
    assert set(sub.of_kind(RecursiveEstimator)) >= set(checked) and "map_cell" not in sub
    truth = search_truth(names)
    trace = evaluate_run(sub.build(), runs[0], truth)
    messages = RunLogReader(search_logs[0]).messages(prefix="/beliefs/")
    logged = {(t.removeprefix("/beliefs/"), s): m for t, s, m in messages}
    for n in checked:
        assert len(trace.steps[n]) == len(runs[0]) == 26
        for k, e, c in zip(trace.steps[n], trace.errors[n], trace.covs[n]):
            frame = runs[0][k]
            mean, cov = logged[(n, frame.step)]["mean"], logged[(n, frame.step)]["cov"]
            np.testing.assert_allclose(e + truth(frame)[n], mean, atol=1e-9)
            np.testing.assert_allclose(c, cov, atol=1e-12)


def test_search_consistency_rows(search_logs):
    from wtfg.tasks.search.consistency import search_consistency

    rows = search_consistency(search_logs, noise_scales=(1.0, 3.0), dropouts=(0.0, 0.5), seed=1)
    assert len(rows) == 4 * 12
    by = {(r["estimator"], r["noise_scale"], r["dropout"]): r for r in rows}
    drone = [by[("drone", s, d)] for s in (1.0, 3.0) for d in (0.0, 0.5)]
    assert [r["measurements"] for r in drone][0] == 26 > drone[1]["measurements"] > 0
    assert drone[2]["rmse"] > drone[0]["rmse"]  # three times the noise, matched in the graph
    assert {r["group"] for r in rows} == {"drone", "ground", "target", "target, ground frame"}


def test_search_consistency_pools_groups(search_logs):
    from wtfg.tasks.search.consistency import search_consistency

    single = search_consistency(search_logs)
    pooled = {r["group"]: r for r in search_consistency(search_logs, by="group")}
    assert set(pooled) == {"drone", "ground", "target", "target, ground frame"}
    targets = [r for r in single if r["group"] == "target"]
    assert pooled["target"]["steps"] == sum(r["steps"] for r in targets) == 5 * 26
    assert pooled["target"]["measurements"] == sum(r["measurements"] for r in targets)
    assert pooled["drone"]["nees_mean"] == pytest.approx(next(r for r in single if r["group"] == "drone")["nees_mean"])
    seen = {r["group"]: r for r in search_consistency(search_logs, by="group", discovered_only=True)}
    assert seen["drone"] == pooled["drone"]
    assert seen["target"]["steps"] < pooled["target"]["steps"]  # the steps before a sighting are left out
    assert seen["target"]["measurements"] == pooled["target"]["measurements"]
    with pytest.raises(ValueError, match="by must be"):
        search_consistency(search_logs, by="robot")


def test_estimate_search_writes_the_table_and_the_figure(search_logs, tmp_path):
    import json

    from wtfg.tasks.search.consistency import estimate_search

    s = estimate_search(search_logs[0].parent, tmp_path, noise_scales=(1.0, 2.0), dropouts=(0.0,))
    assert len(s["rows"]) == 3 * 4  # matched at 1 and 2, assumed ×1 at 2; four groups
    assert json.loads((tmp_path / "consistency.json").read_text())["rows"] == s["rows"]
    assert len((tmp_path / "consistency.csv").read_text().splitlines()) == 1 + len(s["rows"])
    assert (tmp_path / "consistency.png").stat().st_size > 10_000
    with pytest.raises(FileNotFoundError, match="record runs first"):
        estimate_search(tmp_path / "missing", tmp_path)


def test_cli_estimate_search_prints_the_table_and_names_a_missing_folder(search_logs, tmp_path, capsys):
    from wtfg.cli import main

    out = tmp_path / "cli"
    assert main(["estimate", "search", "--data", str(search_logs[0].parent), "--noise-scales", "1",
                 "--dropouts", "0", "--assumed", "matched", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "4 rows" in printed and "nees_mean" in printed and (out / "consistency.csv").is_file()
    assert main(["estimate", "search", "--data", str(tmp_path / "missing"), "--out", str(out), "--quiet"]) == 2
    assert "record runs first" in capsys.readouterr().err


def test_search_estimators_in_their_consistent_configuration_pass_the_drone_check(search_logs):
    """The fast suite's check of one group (the full table is the slow test in test_search_consistency.py):
    with fresh noise on the recorded trajectory, the drone's mean NEES lies in its run-level interval and its
    NIS in its chi-square interval."""
    from wtfg.tasks.search.config import CONSISTENT_ESTIMATION
    from wtfg.tasks.search.consistency import search_consistency

    rows = {r["group"]: r for r in search_consistency(search_logs, by="group", replicates=12, seed=3,
                                                      graph_options=CONSISTENT_ESTIMATION)}
    drone = rows["drone"]
    assert drone["replicates"] == 12 and drone["fresh_noise"] and drone["nees_mc_runs"] == 12
    assert drone["nees_mc_inside"] and drone["nis_inside"], drone
    with pytest.raises(ValueError, match="not search graph options"):
        search_consistency(search_logs, graph_options={"drone_noise": 1.0})
