"""Cross-covariance tracking (the consider fold) against a textbook Schmidt–Kalman filter on the joint state."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from wtfg.factors import Abs2Rel2D, DirectMeasurement, Velocity

from wtfg.components import Action, RecursiveEstimator, Sensor
from wtfg.estimation import gaussian_covariance
from wtfg.graph import Graph

DT, Q, R_GPS, R_SIGHT, R_LIDAR = 0.1, 1e-4**2, 0.01**2, 0.01**2, 0.05**2
BLOCKS = {"drone": slice(0, 2), "target": slice(2, 4), "ground": slice(4, 6), "relative": slice(6, 8)}
PRIOR = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 4.0, 4.0])


def chain(track: bool, *, lag: int | None = None, gate=None) -> Graph:
    """The search graph's re-use pattern in miniature: a drone fixes a target from its own estimate at every
    sighting, and a ground robot's frame ties its view of the target to both estimates at every step."""
    e = dict(cross_covariances=track, lag=lag)
    return Graph().add(
        Action("vd", 2), Action("vg", 2),
        Sensor("gps_d", 2, R_GPS), Sensor("sight", 2, R_SIGHT), Sensor("gps_g", 2, R_GPS), Sensor("lidar", 2, R_LIDAR),
        RecursiveEstimator("drone", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("vd", DT), process_noise=Q, **e),
        DirectMeasurement("drone_fix", "drone", "gps_d", 2, gate=gate),
        RecursiveEstimator("target", 2, ([0.0, 0.0], [1.0, 1.0]), process_noise=1e-12, **e),
        Abs2Rel2D("sighted", "sight", "drone", "target", updates=("target",), gate=gate),
        RecursiveEstimator("ground", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("vg", DT), process_noise=Q, **e),
        DirectMeasurement("ground_fix", "ground", "gps_g", 2, gate=gate),
        RecursiveEstimator("relative", 2, ([0.0, 0.0], [4.0, 4.0]), Velocity("vg", DT, gain=-1.0), process_noise=Q,
                           **e),
        Abs2Rel2D("frame", "relative", "ground", "target"),
        DirectMeasurement("lidar_fix", "relative", "lidar", 2, gate=gate),
    )


def simulate(seed: int, steps: int, *, missing: float = 0.0):
    """True positions and the readings of the chain (sightings every third step, LiDAR every seventh, each
    reading also missing with probability ``missing``)."""
    rng = np.random.default_rng(seed)
    d, t, g = rng.uniform(-0.5, 0.5, (3, 2))
    frames = []
    for k in range(steps):
        vd, vg = rng.normal(size=2) * 0.5, rng.normal(size=2) * 0.2
        d, g = d + vd * DT, g + vg * DT
        z = {"gps_d": d + rng.normal(size=2) * R_GPS**0.5, "gps_g": g + rng.normal(size=2) * R_GPS**0.5}
        if k % 3 == 0:
            z["sight"] = t - d + rng.normal(size=2) * R_SIGHT**0.5
        if k % 7 == 3:
            z["lidar"] = t - g + rng.normal(size=2) * R_LIDAR**0.5
        z = {n: v for n, v in z.items() if rng.random() >= missing}
        frames.append((z, {"vd": vd, "vg": vg}, {"drone": d, "target": t, "ground": g, "relative": t - g}))
    return frames


class SchmidtKalman:
    """The joint-state Schmidt–Kalman filter: one covariance over all four positions; each estimator's update
    moves only its own block of the mean (the other states are considered, not estimated), with the full
    innovation covariance and the Joseph form."""

    def __init__(self):
        self.x, self.P = np.zeros(8), PRIOR.copy()

    def predict(self, name: str, shift: np.ndarray, q: float) -> None:
        self.x[BLOCKS[name]] += shift
        self.P[BLOCKS[name], BLOCKS[name]] += q * np.eye(2)

    def update(self, name: str, rows: list[tuple[dict[str, float], np.ndarray, float]]) -> None:
        """``rows``: per measurement ``({state: ±1}, z, variance)`` of ``z = Σ ±x_state + noise``."""
        H = np.zeros((2 * len(rows), 8))
        R = np.zeros((2 * len(rows),) * 2)
        nu = np.zeros(2 * len(rows))
        for i, (terms, z, var) in enumerate(rows):
            for n, sign in terms.items():
                H[2 * i:2 * i + 2, BLOCKS[n]] = sign * np.eye(2)
            R[2 * i:2 * i + 2, 2 * i:2 * i + 2] = var * np.eye(2)
            nu[2 * i:2 * i + 2] = z - H[2 * i:2 * i + 2] @ self.x
        K = np.zeros((8, len(nu)))
        K[BLOCKS[name]] = (self.P @ H.T @ np.linalg.inv(H @ self.P @ H.T + R))[BLOCKS[name]]
        A = np.eye(8) - K @ H
        self.x = self.x + K @ nu
        self.P = A @ self.P @ A.T + K @ R @ K.T

    def step(self, z: dict, u: dict) -> None:  # the graph's update order: drone, target, ground, relative
        self.predict("drone", u["vd"] * DT, Q)
        if "gps_d" in z:
            self.update("drone", [({"drone": 1}, z["gps_d"], R_GPS)])
        self.predict("target", np.zeros(2), 1e-12)
        if "sight" in z:
            self.update("target", [({"target": 1, "drone": -1}, z["sight"], R_SIGHT)])
        self.predict("ground", u["vg"] * DT, Q)
        if "gps_g" in z:
            self.update("ground", [({"ground": 1}, z["gps_g"], R_GPS)])
        self.predict("relative", -u["vg"] * DT, Q)
        rows = [({"target": 1, "ground": -1, "relative": -1}, np.zeros(2), 0.0)]  # the exact frame tie
        if "lidar" in z:
            rows.append(({"relative": 1}, z["lidar"], R_LIDAR))
        self.update("relative", rows)


def _step(world, z, u):
    return world.step({n: torch.tensor(v) for n, v in z.items()}, {n: torch.tensor(v) for n, v in u.items()},
                      gradients=False)


@pytest.mark.parametrize("lag", [None, 5])
def test_consider_fold_is_the_schmidt_kalman_filter_with_readings_missing_at_random(lag):
    world, ref = chain(True, lag=lag).build(), SchmidtKalman()
    assert world.correlations.names == ("drone", "target", "ground", "relative")
    worst = {"mean": 0.0, "cov": 0.0, "joint": 0.0}
    for z, u, _ in simulate(3, 200, missing=0.2):
        beliefs = _step(world, z, u).beliefs
        ref.step(z, u)
        for n, s in BLOCKS.items():
            P = ref.P[s, s]
            worst["mean"] = max(worst["mean"], float(np.abs(beliefs[n].mean.numpy() - ref.x[s]).max()))
            worst["cov"] = max(worst["cov"], float(np.abs(beliefs[n].cov.numpy() - P).max() / np.abs(P).max()))
        gap = np.abs(world.correlations.joint - ref.P).max() / np.abs(ref.P).max()
        worst["joint"] = max(worst["joint"], float(gap))
    assert worst["mean"] < 1e-9 and worst["cov"] < 1e-9 and worst["joint"] < 1e-9, worst
    assert abs(world.correlations.block("relative", "target")).max() > 1e-6  # the ties did correlate them


def _mean_nees(track: bool, runs: int = 24, steps: int = 90) -> dict[str, float]:
    world, out = chain(track).build(), {n: [] for n in BLOCKS}
    for seed in range(runs):
        world.reset()
        for k, (z, u, truth) in enumerate(simulate(100 + seed, steps)):
            beliefs = _step(world, z, u).beliefs
            if k >= 10:  # from the first sighting on
                for n in BLOCKS:
                    e = beliefs[n].mean.numpy() - truth[n]
                    out[n].append(float(e @ np.linalg.solve(beliefs[n].cov.numpy(), e)))
    return {n: float(np.mean(v)) for n, v in out.items()}


def test_re_used_estimates_are_consistent_with_the_consider_fold_and_overconfident_without():
    """Monte-Carlo NEES (2 for a consistent 2-D estimate): AICON's fold counts the target and the ground robot
    again at every frame tie and the drone again at every sighting; the consider fold does not."""
    aicon, consider = _mean_nees(False), _mean_nees(True)
    assert aicon["relative"] > 10.0 and aicon["target"] > 2.5, aicon
    for n in BLOCKS:
        assert 1.7 < consider[n] < 2.3, (n, consider)


def test_without_tracked_correlations_the_update_is_aicon_s():
    """Tracking changes nothing until an estimate is re-used: the first step (no cross-covariance yet) and an
    estimator that reads no tracked estimate are updated exactly as AICON's fold does."""
    frames = simulate(5, 30)
    plain, tracked = chain(False).build(), chain(True).build()
    first = [(_step(w, *frames[0][:2]).beliefs) for w in (plain, tracked)]
    for n in BLOCKS:
        assert torch.allclose(first[0][n].mean, first[1][n].mean, atol=1e-12, rtol=0)
        assert torch.allclose(first[0][n].cov, first[1][n].cov, atol=1e-15, rtol=0)
    for z, u, _ in frames[1:]:
        a, b = _step(plain, z, u).beliefs, _step(tracked, z, u).beliefs
        for n in ("drone", "ground"):
            assert torch.allclose(a[n].mean, b[n].mean, atol=1e-12, rtol=0)
            assert torch.allclose(a[n].cov, b[n].cov, atol=1e-15, rtol=0)
    assert not torch.allclose(a["relative"].cov, b["relative"].cov, rtol=1e-3)


def test_a_failed_step_leaves_the_cross_covariances_as_they_were(monkeypatch):
    """All or nothing: the last estimator fails after the others (and the ledger) were updated."""
    world = chain(True).build()
    for z, u, _ in simulate(7, 12):
        _step(world, z, u)
    before, beliefs = world.correlations.snapshot(), world.beliefs

    def broken(*args, **kwargs):
        raise RuntimeError("relative's update failed")

    monkeypatch.setattr(world.estimators["relative"], "update", broken)
    z, u, _ = simulate(7, 13)[-1]
    with pytest.raises(RuntimeError, match="relative's update failed"):
        _step(world, z, u)
    assert np.array_equal(world.correlations.joint, before)
    for n, b in world.beliefs.items():
        assert torch.equal(b.mean, beliefs[n].mean)
    monkeypatch.undo()
    _step(world, z, u)
    assert not np.array_equal(world.correlations.joint, before)


def test_the_batched_backend_refuses_tracked_cross_covariances():
    with pytest.raises(ValueError, match="cross-covariances.*GTSAM backend"):
        chain(True).build(backend="torch", batch=2)


def test_gtsam_noise_models_keep_the_correlations_of_small_covariances():
    """GTSAM's default ("smart") Gaussian model takes off-diagonals below 1e-9 for zero: a millimetre-scale
    covariance with a correlation of 1e-4 loses it. The estimators' models keep it."""
    import gtsam

    P = np.array([[3.4e-6, 4.8e-10], [4.8e-10, 3.4e-6]])

    def covariance(model):
        R = model.R()
        return np.linalg.inv(R.T @ R)

    assert abs(covariance(gtsam.noiseModel.Gaussian.Covariance(P))[0, 1]) < 1e-20  # the pitfall
    assert np.abs(covariance(gaussian_covariance(P)) - P).max() < 1e-12 * np.abs(P).max()
    assert isinstance(gaussian_covariance(np.diag([1e-6, 2e-6])), gtsam.noiseModel.Diagonal)


def test_a_bounded_velocity_stops_at_the_walls_and_its_jacobians_match_finite_differences():
    v = Velocity("u", 0.1, bounds=(-1.0, 1.0))
    x = torch.tensor([[0.95, 0.2]], dtype=torch.float64)
    u = torch.tensor([[1.0, -0.5]], dtype=torch.float64)
    assert torch.allclose(v.predict(x, u), torch.tensor([[1.0, 0.15]], dtype=torch.float64))
    F, G = v.jacobians(x, u)
    assert torch.equal(F[0], torch.diag(torch.tensor([0.0, 1.0], dtype=torch.float64)))
    assert torch.equal(G[0], torch.diag(torch.tensor([0.0, 0.1], dtype=torch.float64)))
    x_in = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    Fx, Gx = torch.autograd.functional.jacobian(lambda a, b: v.predict(a, b), (x_in, u))
    F, G = v.jacobians(x_in, u)
    assert torch.allclose(F[0], Fx[0, :, 0]) and torch.allclose(G[0], Gx[0, :, 0])
    assert v.gtsam_factor(0, 1, [u], None) is None  # not the native between factor
    with pytest.raises(ValueError, match="bounds"):
        Velocity("u", 0.1, bounds=(1.0, -1.0))


def test_a_considered_bias_counts_a_repeated_error_once():
    """A static point fixed 20 times by a sensor whose error is one bias per run plus a little white noise:
    folded as white noise the estimate claims ~1/20 of the error's variance; with the bias considered its
    covariance stays at the bias's, and the Monte-Carlo NEES is 2."""
    from wtfg.factors import BiasedMeasurement, GaussMarkov

    bias_std, white_std = 0.02, 0.005

    def world(bias: bool):
        g = Graph().add(Sensor("fix", 2, white_std**2 if bias else bias_std**2 + white_std**2),
                        RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0]), process_noise=1e-12,
                                           cross_covariances=bias))
        if bias:
            process = GaussMarkov(1000.0)
            g.add(RecursiveEstimator("b", 2, ([0.0, 0.0], [bias_std**2] * 2), process,
                                     process_noise=process.stationary_noise(bias_std), cross_covariances=True),
                  BiasedMeasurement("read", "x", "b", "fix", 2, gate=None))
        else:
            g.add(DirectMeasurement("read", "x", "fix", 2, gate=None))
        return g.build()

    out = {}
    for bias in (False, True):
        w, values = world(bias), []
        for seed in range(200):
            rng = np.random.default_rng(seed)
            x, b = rng.uniform(-0.5, 0.5, 2), rng.normal(size=2) * bias_std
            w.reset()
            for _ in range(20):
                belief = w.step({"fix": torch.tensor(x + b + rng.normal(size=2) * white_std)}).beliefs["x"]
            e = belief.mean.numpy() - x
            values.append(float(e @ np.linalg.solve(belief.cov.numpy(), e)))
        out[bias] = (float(np.mean(values)), float(belief.cov[0, 0]) ** 0.5)
    assert out[False][0] > 10.0 and out[False][1] < 0.3 * bias_std, out
    assert 1.6 < out[True][0] < 2.4 and out[True][1] > 0.9 * bias_std, out


def test_paths_through_the_consider_fold_are_the_derivative_of_the_estimate():
    """Central finite differences through the GTSAM estimators (re-run from reset, only the last action
    perturbed) against the path-gradient sums, on the chain with its estimates re-used: the consider terms
    are functions of covariances only, which the actions do not move on a linear-Gaussian graph."""
    from wtfg.components import Goal
    from wtfg.gradcheck import check_paths

    g = chain(True).add(Goal("reach", ("relative",), lambda r: 0.5 * (r.mean**2).sum()),
                        Goal("watch", ("target", "drone"), lambda t, d: 0.5 * ((t.mean - d.mean) ** 2).sum()))
    frames = simulate(11, 8)
    z = [{n: v for n, v in f[0].items()} for f in frames]
    u = [dict(f[1]) for f in frames]
    rows = check_paths(g.build(), z, u, eps=1e-3)
    assert {(r.goal, r.action) for r in rows} == {("reach", "vg"), ("reach", "vd"), ("watch", "vd")}
    worst = max(rows, key=lambda r: r.error)
    assert worst.error < 1e-8, worst
