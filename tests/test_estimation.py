"""GTSAM estimation against a textbook Kalman filter, the torch twin, bounded state, failures."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from wtfg.factors import DirectMeasurement, Velocity

from wtfg import (
    Action,
    AiconGraph,
    Belief,
    EstimationError,
    FunctionInterconnection,
    Goal,
    Graph,
    GtsamEstimator,
    ProcessModel,
    RecursiveEstimator,
    Sensor,
)
from wtfg.estimation import BoundFactor
from wtfg.surrogate import TwinFactor, twin_update

F64 = torch.float64
DT = 0.1
TOL = 1e-8


class LinearProcess(ProcessModel):
    """``x_t = F x_{t-1} + B u`` with analytic Jacobians."""

    def __init__(self, F, B, action: str):
        super().__init__((action,))
        self.F = torch.as_tensor(F, dtype=F64)
        self.B = torch.as_tensor(B, dtype=F64)

    def predict(self, x, u):
        return x @ self.F.T + u @ self.B.T

    def jacobians(self, x, u):
        n = x.shape[0]
        return self.F.expand(n, *self.F.shape), self.B.expand(n, *self.B.shape)


def cv_model(dt: float = DT):
    """4-D constant-velocity state (px, py, vx, vy) driven by a 2-D acceleration."""
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    F = np.block([[I2, dt * I2], [Z2, I2]])
    B = np.vstack([0.5 * dt**2 * I2, dt * I2])
    return F, B


class KalmanFilter:
    """Textbook KF: predict with (F, B, Q), update with (H, R) on ``y = H x + noise``."""

    def __init__(self, mean, cov):
        self.m = np.array(mean, dtype=float)
        self.P = np.array(cov, dtype=float)

    def predict(self, F, B, Q, u):
        self.m = F @ self.m + B @ u
        self.P = F @ self.P @ F.T + Q

    def update(self, H, R, y):
        S = H @ self.P @ H.T + R
        K = self.P @ H.T @ np.linalg.inv(S)
        self.m = self.m + K @ (y - H @ self.m)
        I_KH = np.eye(len(self.m)) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T


def assert_belief(belief: Belief, kf: KalmanFilter, tol: float = TOL, what: str = ""):
    mean, cov = belief.numpy()
    np.testing.assert_allclose(mean, kf.m, rtol=0, atol=tol, err_msg=f"mean {what}")
    np.testing.assert_allclose(cov, kf.P, rtol=0, atol=tol, err_msg=f"cov {what}")


# ----------------------------------------------------------------------------------------------
# One estimator, two asynchronous sensors


POS_R = np.diag([0.04, 0.09])
VEL_R = np.array([[0.02, 0.005], [0.005, 0.03]])
Q4 = np.diag([1e-4, 2e-4, 1e-2, 2e-2])
PRIOR = (np.array([0.5, -0.3, 0.0, 0.1]), np.diag([1.0, 2.0, 0.5, 0.5]))


def cv_graph(*, lag: int = 5, reanchor_every: int = 30):
    F, B = cv_model()
    g = Graph().add(
        Action("acc", 2),
        Sensor("pos", 2, POS_R),
        Sensor("vel", 2, VEL_R),
        RecursiveEstimator("x", 4, PRIOR, LinearProcess(F, B, "acc"), Q4, lag=lag, reanchor_every=reanchor_every),
        # the readings are random numbers, not the model's: no innovation gate, so every one is used as the KF does
        DirectMeasurement("x_pos", "x", "pos", indices=[0, 1], gate=None),
        DirectMeasurement("x_vel", "x", "vel", indices=[2, 3], gate=None),
        Goal("reach", ("x",), lambda b: (b.mean[:2] ** 2).sum()),
    )
    return g.build()


def cv_data(steps: int, seed: int):
    """Actions, position (random gaps, sometimes None) and velocity (every 3rd step) readings."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(steps):
        z = {}
        r = rng.random()
        if r < 0.6:
            z["pos"] = rng.normal(size=2)
        elif r < 0.8:
            z["pos"] = None  # explicitly missing
        if k % 3 == 2:
            z["vel"] = rng.normal(size=2) * 0.3
        out.append((z, {"acc": rng.normal(size=2)}))
    return out


def test_graph_estimator_equals_kalman_filter_with_asynchronous_sensors():
    F, B = cv_model()
    world = cv_graph()
    kf = KalmanFilter(*PRIOR)
    H_pos = np.eye(4)[:2]
    H_vel = np.eye(4)[2:]
    used = {"pos": 0, "vel": 0}
    for k, (z, u) in enumerate(cv_data(200, seed=1)):
        res = world.step(z, u, gradients=False)
        kf.predict(F, B, Q4, u["acc"])
        if z.get("pos") is not None:
            kf.update(H_pos, POS_R, z["pos"])
            used["pos"] += 1
        if z.get("vel") is not None:
            kf.update(H_vel, VEL_R, z["vel"])
            used["vel"] += 1
        assert_belief(res.beliefs["x"], kf, what=f"at step {k + 1}")
    assert 0 < used["pos"] < 200 and used["vel"] == 66  # the test really exercised gaps


def test_standalone_gtsam_estimator_and_twin_equal_kalman_filter():
    F, B = cv_model()
    spec = RecursiveEstimator("x", 4, PRIOR, LinearProcess(F, B, "acc"), Q4, lag=4, reanchor_every=25)
    pos = DirectMeasurement("x_pos", "x", "pos", indices=[0, 1])
    vel = DirectMeasurement("x_vel", "x", "vel", indices=[2, 3])
    est = GtsamEstimator(spec)
    kf = KalmanFilter(*PRIOR)
    for k, (z, u) in enumerate(cv_data(200, seed=2)):
        acc = torch.tensor(u["acc"], dtype=F64)
        bound, twin = [], []
        kf.predict(F, B, Q4, u["acc"])
        for ic, name, R, H in ((pos, "pos", POS_R, np.eye(4)[:2]), (vel, "vel", VEL_R, np.eye(4)[2:])):
            if z.get(name) is None:
                continue
            zt = torch.tensor(z[name], dtype=F64).unsqueeze(0)
            Rt = torch.tensor(R, dtype=F64)
            bound.append(BoundFactor(ic, 0, (None, zt), Rt))
            twin.append(TwinFactor(ic, 0, (None, zt), (None, Rt)))
            kf.update(H, R, z[name])
        prior = est.belief
        post = est.update([acc], bound)
        assert_belief(post, kf, what=f"GTSAM at step {k + 1}")
        tw = twin_update(spec, prior, [acc], twin)
        assert_belief(tw, kf, what=f"twin at step {k + 1}")


class MotionNoiseProcess(LinearProcess):
    """Process noise that grows with the commanded motion: ``Q(u) = Q0 + diag(|B u|²)``."""

    def noise(self, x, u):
        return torch.as_tensor(Q4, dtype=F64) * 0.1 + torch.diag(torch.cat([(u @ self.B.T)[0] ** 2]))


def test_control_dependent_process_noise_equals_a_kalman_filter_with_that_noise():
    F, B = cv_model()
    process = MotionNoiseProcess(F, B, "acc")
    spec = RecursiveEstimator("x", 4, PRIOR, process, Q4, lag=4, reanchor_every=25)
    pos = DirectMeasurement("x_pos", "x", "pos", indices=[0, 1])
    est = GtsamEstimator(spec)
    kf = KalmanFilter(*PRIOR)
    for k, (z, u) in enumerate(cv_data(100, seed=4)):
        acc = torch.tensor(u["acc"], dtype=F64)
        Q = process.noise(None, acc.unsqueeze(0)).numpy()
        assert not np.allclose(Q, Q4)  # the test would pass trivially with the constant noise
        kf.predict(F, B, Q, u["acc"])
        bound, twin = [], []
        if z.get("pos") is not None:
            zt = torch.tensor(z["pos"], dtype=F64).unsqueeze(0)
            Rt = torch.tensor(POS_R, dtype=F64)
            bound.append(BoundFactor(pos, 0, (None, zt), Rt))
            twin.append(TwinFactor(pos, 0, (None, zt), (None, Rt)))
            kf.update(np.eye(4)[:2], POS_R, z["pos"])
        prior = est.belief
        post = est.update([acc], bound)
        assert_belief(post, kf, what=f"GTSAM at step {k + 1}")
        assert_belief(twin_update(spec, prior, [acc], twin), kf, what=f"twin at step {k + 1}")


# ----------------------------------------------------------------------------------------------
# Two estimators, one-directional interconnection (folded noise J Σ Jᵀ)

M = np.array([[1.0, 0.2, 0.3, 0.0], [-0.1, 0.9, 0.0, 0.4]])
REL_R = np.diag([0.05, 0.02])
REL_NOISE = np.array([[0.01, 0.002], [0.002, 0.015]])  # the regularity's own noise
QB = np.diag([1e-3, 2e-3])
PRIOR_B = (np.array([1.0, 2.0]), np.diag([4.0, 3.0]))


def relative_ic():
    """``h(b, x, rel) = b - M x - rel``: the object ``b`` seen relative to the robot, feeding only ``b``."""
    Mt = torch.tensor(M, dtype=F64)
    return FunctionInterconnection(
        "b_rel", ("b", "x", "rel"), 2, lambda b, x, rel: b - x @ Mt.T - rel, noise=REL_NOISE, updates=["b"],
        gate=None,  # random readings (not the model's), all used as the textbook KF does
    )


def test_one_directional_interconnection_folds_other_estimate_as_measurement():
    F, B = cv_model()
    world = Graph().add(
        Action("acc", 2),
        Sensor("pos", 2, POS_R),
        Sensor("rel", 2, REL_R),
        RecursiveEstimator("x", 4, PRIOR, LinearProcess(F, B, "acc"), Q4),
        RecursiveEstimator("b", 2, PRIOR_B, process_noise=QB),
        DirectMeasurement("x_pos", "x", "pos", indices=[0, 1], gate=None),
        relative_ic(),
        Goal("near", ("b", "x"), lambda b, x: ((b.mean - x.mean[:2]) ** 2).sum()),
    ).build()
    assert world.order == ("x", "b")
    kf_x, kf_b = KalmanFilter(*PRIOR), KalmanFilter(*PRIOR_B)
    ic = world.structure.interconnections["b_rel"]
    rng = np.random.default_rng(3)
    n_rel = 0
    for k in range(200):
        z = {"pos": rng.normal(size=2) if rng.random() < 0.7 else None}
        if rng.random() < 0.5:
            z["rel"] = rng.normal(size=2)
        u = {"acc": rng.normal(size=2)}
        prior_b = world.estimators["b"].belief
        res = world.step(z, u, gradients=False)
        kf_x.predict(F, B, Q4, u["acc"])
        if z["pos"] is not None:
            kf_x.update(np.eye(4)[:2], POS_R, z["pos"])
        assert_belief(res.beliefs["x"], kf_x, what=f"x at step {k + 1}")
        kf_b.predict(np.eye(2), np.zeros((2, 1)), QB, np.zeros(1))
        if "rel" in z:
            n_rel += 1
            # b = M x + rel + noise: x's estimate is a measurement with extra covariance M Σx Mᵀ.
            R_eff = REL_NOISE + REL_R + M @ kf_x.P @ M.T
            kf_b.update(np.eye(2), R_eff, M @ kf_x.m + z["rel"])
            # the twin of b's update, from the same residual
            x_post = res.beliefs["x"]
            zt = torch.tensor(z["rel"], dtype=F64).unsqueeze(0)
            tf = TwinFactor(ic, 0, (None, x_post.mean.unsqueeze(0), zt), (None, x_post.cov, world.sensors["rel"].cov))
            tw = twin_update(world.structure.estimators["b"], prior_b, [], [tf])
            assert_belief(tw, kf_b, what=f"twin of b at step {k + 1}")
        assert_belief(res.beliefs["b"], kf_b, what=f"b at step {k + 1}")
    assert 50 < n_rel < 150


# ----------------------------------------------------------------------------------------------
# Bounded state


def _bounded_graph(reanchor: tuple[int, int], lags=(3, 5)):
    F, B = cv_model()
    return Graph().add(
        Action("acc", 2),
        Sensor("pos", 2, POS_R),
        Sensor("rel", 2, REL_R),
        RecursiveEstimator("x", 4, PRIOR, LinearProcess(F, B, "acc"), Q4, lag=lags[0], reanchor_every=reanchor[0]),
        RecursiveEstimator("b", 2, PRIOR_B, process_noise=QB, lag=lags[1], reanchor_every=reanchor[1]),
        DirectMeasurement("x_pos", "x", "pos", indices=[0, 1]),
        relative_ic(),
        Goal("near", ("b", "x"), lambda b, x: ((b.mean - x.mean[:2]) ** 2).sum()),
    ).build()


FACTORS_PER_STEP = 2  # process factor + at most one interconnection factor per estimator here


def _bounds(spec: RecursiveEstimator) -> tuple[int, int, int]:
    """(factor_count, factor_slots, variable_count) bounds.

    Since the last re-anchoring at most ``reanchor_every`` steps have added their factors, and
    each marginalisation adds at most a few marginal factors: the slot array is below
    ``(reanchor_every + 1) * (factors per step + 2)``. The live part covers only the lag window.
    """
    live = (spec.lag + 2) * (FACTORS_PER_STEP + 2)
    slots = (spec.reanchor_every + 1) * (FACTORS_PER_STEP + 2)
    return live, slots, spec.lag + 2


def _run(world: AiconGraph, steps: int, seed: int, check_every: int = 0):
    rng = np.random.default_rng(seed)
    peak = {n: [0, 0, 0] for n in world.estimators}
    for k in range(steps):
        z = {"pos": rng.normal(size=2)} if rng.random() < 0.8 else {}
        if k % 2:
            z["rel"] = rng.normal(size=2)
        world.step(z, {"acc": 0.1 * rng.normal(size=2)}, gradients=False)
        if check_every and (k % check_every == 0 or k == steps - 1):
            for n, e in world.estimators.items():
                for i, v in enumerate((e.factor_count, e.factor_slots, e.variable_count)):
                    peak[n][i] = max(peak[n][i], v)
    return peak


@pytest.mark.parametrize("steps", [1500, pytest.param(5000, marks=pytest.mark.slow)])
def test_smoother_state_stays_bounded_over_many_steps(steps):
    world = _bounded_graph((20, 35))
    peak = _run(world, steps, seed=4, check_every=11)
    for n, e in world.estimators.items():
        live, slots, variables = _bounds(e.spec)
        assert peak[n][0] <= live, (n, peak[n])
        assert peak[n][1] <= slots, (n, peak[n])
        assert peak[n][2] <= variables, (n, peak[n])
        assert e.step == steps
        # the final state is still well-formed after thousands of steps and tens of re-anchorings
        assert torch.isfinite(e.belief.mean).all() and torch.linalg.eigvalsh(e.belief.cov).min() > 0


def test_without_reanchoring_factor_slots_exceed_the_bound():
    """The bound above is tight enough to catch a smoother that never re-anchors."""
    world = _bounded_graph((10**9, 10**9))
    steps = 3 * 35
    _run(world, steps, seed=4)
    for n, e in world.estimators.items():
        _, slots, _ = _bounds(_bounded_graph((20, 35)).structure.estimators[n])
        assert e.factor_slots > slots, (n, e.factor_slots, slots)


# ----------------------------------------------------------------------------------------------
# Failures, rejected measurements, determinism


def _pinned_graph():
    """``x`` pinned to the action by an exact interconnection: the folded noise is zero."""
    return Graph().add(
        Action("u", 2),
        RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0])),
        FunctionInterconnection("pin", ("x", "u"), 2, lambda x, u: x - u),  # noise=None: exact
        Goal("g", ("x",), lambda b: (b.mean**2).sum()),
    ).build()


def test_interconnection_with_singular_noise_raises_estimation_error_naming_it():
    world = _pinned_graph()
    with pytest.raises(EstimationError) as info:
        world.step({}, {"u": [1.0, 2.0]})
    msg = str(info.value)
    assert "estimator 'x'" in msg and "interconnection 'pin'" in msg and "positive definite" in msg


def _nan_jacobian_ic():
    def jac(x, z):
        B = x.shape[0]
        return torch.full((B, 2, 2), float("nan"), dtype=F64), -torch.eye(2, dtype=F64).expand(B, 2, 2)

    return FunctionInterconnection("broken", ("x", "z"), 2, lambda x, z: x - z, jacobians=jac)


def test_nan_jacobian_raises_estimation_error_naming_estimator_and_factors():
    world = Graph().add(
        Action("v", 2),
        Sensor("z", 2, 0.1),
        Sensor("ok", 2, 0.2),
        RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("v", DT), 1e-3),
        _nan_jacobian_ic(),
        DirectMeasurement("fine", "x", "ok", 2),
        Goal("g", ("x",), lambda b: (b.mean**2).sum()),
    ).build()
    world.step({"ok": [0.1, 0.2]}, {"v": [1.0, 0.0]})
    with pytest.raises(EstimationError) as info:
        world.step({"z": [0.0, 0.0], "ok": [0.1, 0.2]}, {"v": [1.0, 0.0]})
    msg = str(info.value)
    for part in ("estimator 'x'", "process", "interconnection 'broken'", "interconnection 'fine'"):
        assert part in msg, (part, msg)
    assert "interconnection 'broken' returns a non-finite residual or Jacobian" in msg
    assert "'fine' returns" not in msg  # the healthy factor is not blamed


def _nan_residual_ic():
    return FunctionInterconnection("broken", ("x", "z"), 2, lambda x, z: x - z + float("nan"),
                                   jacobians=DirectMeasurement("d", "x", "z", 2).jacobians)


@pytest.mark.parametrize("make_broken", [_nan_jacobian_ic, _nan_residual_ic])
def test_estimator_stays_usable_after_a_failed_update(make_broken):
    spec = RecursiveEstimator("x", 2, ([0.3, -0.2], [1.0, 2.0]), process_noise=1e-2)
    ok = DirectMeasurement("m", "x", "z", 2)
    z = torch.tensor([[0.5, 0.5]], dtype=F64)
    good = [BoundFactor(ok, 0, (None, z), 0.1 * torch.eye(2, dtype=F64))]
    broken = [BoundFactor(make_broken(), 0, (None, z), 0.1 * torch.eye(2, dtype=F64))]
    est, ref = GtsamEstimator(spec), GtsamEstimator(spec)
    est.update([], good)
    ref.update([], good)
    before = est.belief
    with pytest.raises(EstimationError, match=r"(?s)estimator 'x'.*interconnection 'broken' returns a non-finite"):
        est.update([], broken)
    assert est.belief is before and est.step == 1
    for _ in range(3):
        a, b = est.update([], good), ref.update([], good)
        assert torch.allclose(a.mean, b.mean, atol=1e-12, rtol=0) and torch.allclose(a.cov, b.cov, atol=1e-12, rtol=0)


def test_a_failed_graph_step_leaves_every_estimator_as_it_was():
    """All or nothing: when a later estimator fails, the ones already updated go back."""
    world = Graph().add(
        Action("v", 2),
        Sensor("ok", 2, 0.2),
        Sensor("z", 2, 0.1),
        RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("v", DT), 1e-3),
        RecursiveEstimator("y", 2, ([0.0, 0.0], [1.0, 1.0]), process_noise=1e-3),
        DirectMeasurement("fine", "x", "ok", 2),
        FunctionInterconnection("broken", ("y", "x", "z"), 2, lambda y, x, z: y - x - z + float("nan"),
                                jacobians=lambda y, x, z: (torch.eye(2, dtype=F64).expand(y.shape[0], 2, 2),
                                                           -torch.eye(2, dtype=F64).expand(y.shape[0], 2, 2),
                                                           -torch.eye(2, dtype=F64).expand(y.shape[0], 2, 2)),
                                updates=["y"]),
        Goal("g", ("y",), lambda b: (b.mean**2).sum()),
    ).build()
    assert world.order == ("x", "y")
    world.step({"ok": [0.1, 0.2]}, {"v": [1.0, 0.0]})
    before = world.beliefs
    with pytest.raises(EstimationError, match="estimator 'y'"):
        world.step({"ok": [0.3, 0.2], "z": [0.0, 0.0]}, {"v": [1.0, 0.0]})
    assert world.step_count == 1
    assert all(world.beliefs[n] is before[n] for n in before)
    assert all(e.step == 1 for e in world.estimators.values())


@pytest.mark.parametrize("bad", [[float("nan"), 0.1], [0.2, float("inf")]])
def test_non_finite_measurement_is_rejected_and_treated_as_missing(bad):
    data = cv_data(12, seed=5)
    a, b = cv_graph(), cv_graph()
    for k, (z, u) in enumerate(data):
        z_missing = dict(z)
        z_bad = dict(z)
        if k in (4, 9):
            z_bad["pos"] = bad
            z_missing.pop("pos", None)
        if k in (4, 9):
            with pytest.warns(UserWarning, match=r"sensor 'pos'.*not finite"):
                ra = a.step(z_bad, u)
        else:
            ra = a.step(z_bad, u)
        rb = b.step(z_missing, u)
        assert torch.equal(ra.beliefs["x"].mean, rb.beliefs["x"].mean)
        assert torch.equal(ra.beliefs["x"].cov, rb.beliefs["x"].cov)
        assert torch.isfinite(ra.beliefs["x"].mean).all()


def test_same_seed_gives_bit_identical_beliefs_and_gradients():
    def run():
        world = _bounded_graph((15, 15))
        rng = np.random.default_rng(6)
        out = []
        for k in range(60):
            z = {"pos": rng.normal(size=2)} if rng.random() < 0.8 else {}
            if k % 3:
                z["rel"] = rng.normal(size=2)
            res = world.step(z, {"acc": rng.normal(size=2)}, gradients=(k % 10 == 0))
            out.append(res)
        return out

    r1, r2 = run(), run()
    for a, b in zip(r1, r2):
        for n in a.beliefs:
            assert torch.equal(a.beliefs[n].mean, b.beliefs[n].mean)
            assert torch.equal(a.beliefs[n].cov, b.beliefs[n].cov)
        assert a.goal_costs == b.goal_costs
        if a.paths is not None:
            for ga, gb in zip(a.paths.gradients, b.paths.gradients):
                assert torch.equal(ga, gb)
    assert any(r.paths is not None for r in r1)



@pytest.mark.parametrize("variance, q", [(25.0, 1e-6), (4.0, 1e-8), (1.0, 1e-9)])
def test_broad_prior_on_a_static_quantity_with_tiny_process_noise_is_well_posed(variance, q):
    """Unmeasured static quantity: prior variance / process noise up to 1e9 must not be 'indeterminate'."""
    est = GtsamEstimator(RecursiveEstimator("t", 2, ([1.0, -1.0], [variance, variance]), process_noise=q))
    for _ in range(12):  # past the lag: marginalisation included
        b = est.update([], [])
    assert torch.allclose(b.mean, torch.tensor([1.0, -1.0], dtype=F64))
    assert torch.allclose(torch.diagonal(b.cov), torch.full((2,), variance + 12 * q, dtype=F64), rtol=1e-9)


def _rts(zs, prior_var, q, r):
    """Textbook Kalman filter + Rauch–Tung–Striebel smoother of a scalar random walk read directly:
    the smoothed means and variances of states 1..len(zs) (state 0 is the prior's)."""
    m, P, ms, Ps, mp, Pp = 0.0, prior_var, [], [], [], []
    for z in zs:
        m_pred, P_pred = m, P + q
        K = P_pred / (P_pred + r)
        m, P = m_pred + K * (z - m_pred), (1 - K) * P_pred
        mp.append(m_pred), Pp.append(P_pred), ms.append(m), Ps.append(P)
    for k in range(len(zs) - 2, -1, -1):
        C = Ps[k] / Pp[k + 1]
        ms[k] += C * (ms[k + 1] - mp[k + 1])
        Ps[k] += C * C * (Ps[k + 1] - Pp[k + 1])
    return np.array(ms), np.array(Ps)


@pytest.mark.parametrize("reanchor", [1000, 9])
def test_smoothed_track_is_the_rts_smoother_over_the_readings_up_to_each_estimate(reanchor):
    """Linear-Gaussian: each frame's fixed-lag estimate, ``delay`` steps later, equals the RTS smoother of the
    readings up to then (a textbook reference, numpy); where the smoother restarts, or at the end, it equals the
    RTS smoother up to that step, with fewer later readings (never more than ``delay``)."""
    from wtfg.estimation import SmoothedTrack

    q, r, lag, delay, T = 0.05, 0.2, 6, 4, 30
    g = Graph().add(RecursiveEstimator("x", 1, ([0.0], [1.0]), process_noise=q, lag=lag, reanchor_every=reanchor),
                    Sensor("z", 1, r), DirectMeasurement("fix", "x", "z", 1, gate=None))
    world = g.build()
    track = SmoothedTrack(world.estimators["x"], delay)
    zs = np.random.default_rng(3).normal(0.0, 1.0, T).cumsum() * 0.3
    for z in zs:
        world.step({"z": [float(z)]}, {}, gradients=False)
        track()
    track.finish()
    assert len(track.beliefs) == T and all(b is not None for b in track.beliefs)
    refs = [_rts(zs[: h + 1], 1.0, q, r) for h in range(T)]
    for j, b in enumerate(track.beliefs):
        horizons = [h for h in range(j, min(j + delay, T - 1) + 1)
                    if abs(refs[h][0][j] - float(b.mean[0])) < 1e-9 and abs(refs[h][1][j] - float(b.cov[0, 0])) < 1e-9]
        assert horizons, (j, float(b.mean[0]), [refs[h][0][j] for h in range(j, min(j + delay, T - 1) + 1)])
        if reanchor > T and j + delay < T:
            assert horizons == [j + delay], (j, horizons)  # no restart: exactly `delay` later readings


def test_smoothed_track_refuses_a_delay_beyond_the_smoothers_window():
    from wtfg.estimation import SmoothedTrack

    world = Graph().add(RecursiveEstimator("x", 1, ([0.0], [1.0]), lag=3)).build()
    with pytest.raises(ValueError, match="raise its lag"):
        SmoothedTrack(world.estimators["x"], 4)
    with pytest.raises(ValueError, match="outside the smoother's window"):
        world.estimators["x"].smoothed(1)
