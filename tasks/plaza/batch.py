"""The offline bound: GTSAM batch smoothing (Levenberg–Marquardt) of the same measurements.

One pose per frame, as in the recursive run. The factors are GTSAM's own where one exists, so the
bound is an independent implementation of the same models and runs at native speed on whole
datasets:

- odometry: ``BetweenFactorPose2`` with the local step ``(d cos(Δθ/2), d sin(Δθ/2), Δθ)``, which
  is :class:`~wtfg.factors.PlanarOdometry`'s mean model exactly; its motion-dependent covariance
  ``Q`` (world frame, evaluated on dead reckoning) is rotated into the pose's body frame, where
  ``Pose2`` perturbs;
- ranges without a bias estimator: ``RangeFactor2D`` from the pose to a ``Point2`` beacon — an
  estimated beacon (SLAM) with its estimator's prior, or a known one held by a tight prior — with
  the sensor's noise and the same Huber model;
- the range scale ``k`` and bias ``β`` (when the graph estimates them): profiled out. GTSAM has no
  scaled or biased range factor, and a ``gtsam.CustomFactor`` is no way out: the Python wrapper
  hands each call a copy of all values, so a few thousand of them make the batch quadratic
  (3 minutes on Plaza1). The calibration is one or two scalars, so the joint minimum is
  ``min_{k,β} [prior(k, β) + min_x E(x; (r − β)/k, σ/k)]``: a bounded search over ``(k, β)``
  (scalar when one is estimated, Nelder–Mead when both are) whose every evaluation is a native
  batch on the calibrated ranges — the same whitened residuals ``(r − kρ − β)/σ`` — warm-started
  from the previous one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from wtfg.tasks.plaza.driver import ACTION, PlazaDriver

from wtfg.estimation import gaussian_covariance

_T = torch.float64
KNOWN_BEACON_STD = 1e-6  # [m] prior std that pins a known beacon
WARM_START_STD = 3.0
"""[m] Range noise of the first batch solve, from dead reckoning. Dead reckoning drifts tens of
metres on Plaza2; with the ranges at their own noise (0.55 m) Levenberg–Marquardt then stops in a
local minimum 16 m off. A solve with broad ranges first (3 m, what the additive-bias model used)
lands near the optimum, and the profile starts from there."""


@dataclass
class BatchResult:
    positions: np.ndarray  # (F, 2) per frame
    beacons: dict
    bias: float | None
    scale: float | None
    drift: float | None
    iterations: int
    error_initial: float
    error_final: float
    seconds: float


def _body_to_world(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def batch_smooth(graph, driver: PlazaDriver, initial: np.ndarray, *, max_iterations: int = 50,
                 bias_tolerance: float = 1e-3, scale_tolerance: float = 1e-4, drift_tolerance: float = 1e-5,
                 start_std: float = WARM_START_STD) -> BatchResult:
    """Batch-smooth the whole run of ``driver`` with the models of ``graph`` (a :class:`wtfg.Graph`).

    Args:
        initial: ``(F, 3)`` initial poses per frame (dead reckoning).
        max_iterations: Levenberg–Marquardt iterations per solve.
        bias_tolerance: [m] the accuracy of the profiled range bias.
        scale_tolerance: the accuracy of the profiled range scale.
        drift_tolerance: [rad/m] the accuracy of the profiled heading drift.
        start_std: [m] the range noise of a first solve that moves the poses off dead reckoning (see
            :data:`WARM_START_STD`; 0: none).
    """
    from scipy.optimize import minimize, minimize_scalar

    from wtfg.components import RecursiveEstimator

    t0 = time.perf_counter()
    estimators = graph.of_kind(RecursiveEstimator)
    problem = _Problem(graph, driver, initial, max_iterations)
    priors = {n: tuple(float(a.reshape(-1)[0]) for a in estimators[n].prior.numpy())
              for n in ("scale", "bias") if n in estimators}
    robot = estimators["robot"]
    if getattr(robot.process, "heading_drift", False):
        mean, cov = robot.prior.numpy()
        priors["drift"] = (float(mean[3]), float(cov[3, 3]))
    profiled = list(priors)
    calibration = {"scale": 1.0, "bias": 0.0, "drift": 0.0} | {n: m for n, (m, _) in priors.items()}
    if start_std > 0:
        problem.solve(**calibration, inflate=start_std)
    if not profiled:
        solution = problem.solve(**calibration)
        return problem.result(solution, {}, time.perf_counter() - t0)
    # searched in prior standard deviations, z = (value − mean) / std, within ±4
    std = {n: math.sqrt(v) for n, (_, v) in priors.items()}
    tolerance = {"scale": scale_tolerance, "bias": bias_tolerance, "drift": drift_tolerance}

    def values_of(z) -> dict:
        return dict(calibration) | {n: priors[n][0] + std[n] * float(x) for n, x in zip(profiled, np.atleast_1d(z))}

    def objective(z) -> float:
        return 0.5 * float(np.sum(np.square(z))) + problem.solve(**values_of(z))["error"]

    xatol = min(tolerance[n] / std[n] for n in profiled)
    if len(profiled) == 1:
        found = minimize_scalar(objective, bounds=(-4.0, 4.0), method="bounded", options={"xatol": xatol})
    else:  # a derivative-free search over the calibration
        found = minimize(objective, np.zeros(len(profiled)), method="Nelder-Mead", bounds=[(-4.0, 4.0)] * len(profiled),
                         options={"xatol": xatol, "fatol": 1e-6})
    best = values_of(found.x)
    solution = problem.solve(**best)
    return problem.result(solution, {n: best[n] for n in profiled}, time.perf_counter() - t0)


class _Problem:
    """The native factor graph of one run, for any value of the profiled calibration (range scale and bias,
    heading drift)."""

    def __init__(self, graph, driver: PlazaDriver, initial: np.ndarray, max_iterations: int):
        import gtsam
        from wtfg.factors import BeaconRange

        from wtfg.components import RecursiveEstimator, Sensor
        from wtfg.interconnection import Interconnection

        estimators = graph.of_kind(RecursiveEstimator)
        sensors = graph.of_kind(Sensor)
        ics = list(graph.of_kind(Interconnection).values())
        if not all(isinstance(ic, BeaconRange) for ic in ics):
            raise ValueError("batch_smooth handles graphs of PlanarOdometry and BeaconRange only")
        robot = estimators["robot"]
        model = robot.process
        X = self.X = lambda k: gtsam.symbol("x", k)  # noqa: E731
        beacons = [n for n in estimators if n.startswith("beacon_")]
        keys = self.keys = {n: gtsam.symbol("b", i) for i, n in enumerate(beacons)}
        fixed, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        gauss = gaussian_covariance
        for n in beacons:
            mean, cov = estimators[n].prior.numpy()
            fixed.add(gtsam.PriorFactorPoint2(keys[n], mean, gauss(cov)))
            values.insert(keys[n], gtsam.Point2(*mean))
        for ic in ics:  # known beacons: a pinned Point2 per range interconnection
            if not ic.has_beacon:
                keys[ic.name] = gtsam.symbol("k", len(keys))
                b = ic.position[0].numpy()
                fixed.add(gtsam.PriorFactorPoint2(keys[ic.name], b,
                                                  gtsam.noiseModel.Isotropic.Sigma(2, KNOWN_BEACON_STD)))
                values.insert(keys[ic.name], gtsam.Point2(*b))
        mean, cov = robot.prior.numpy()
        mean, cov = mean[:3], cov[:3, :3]  # the pose (a heading drift is profiled)
        T0 = _body_to_world(mean[2]).T
        fixed.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*mean), gauss(T0 @ cov @ T0.T)))
        by_sensor = {s: [ic for ic in ics if s in ic.inputs] for s in sensors}
        zero = torch.zeros(1, 2, dtype=_T)
        extra = np.asarray(robot.prior.mean.numpy())[3:]  # the noise model's state beyond the pose
        self.odometry = []  # (k, d, Δθ, noise): the motion of frame k
        self.ranges = []  # (pose key, beacon key, range, offset, gain, std, robust)
        self.frames = 0
        for k, frame in enumerate(driver.frames()):
            self.frames += 1
            values.insert(X(k), gtsam.Pose2(*initial[k]))
            if k > 0:
                u = torch.as_tensor(frame.actions[ACTION], dtype=_T).reshape(1, 2) if ACTION in frame.actions else zero
                state = torch.from_numpy(np.concatenate((initial[k - 1], extra))).unsqueeze(0)
                with torch.no_grad():
                    Q = (model.noise(state, u).numpy() + robot.Q.numpy())[:3, :3]
                d, dth = u[0].tolist()
                T = _body_to_world(initial[k, 2]).T
                self.odometry.append((k, d, dth, gauss(T @ Q @ T.T)))
            for s, z in frame.measurements.items():
                for ic in by_sensor[s]:
                    var = float((sensors[s].cov.numpy() + ic.noise_cov().numpy()).reshape(-1)[0])
                    beacon = keys[ic.inputs[2] if ic.has_beacon else ic.name]
                    offset = 0.0 if ic.has_bias else ic.offset
                    gain = 1.0 if ic.has_scale else ic.gain
                    self.ranges.append((X(k), beacon, float(np.asarray(z).reshape(-1)[0]), offset, gain,
                                        math.sqrt(var), ic.robust))
        self.fixed, self.values, self.initial_values = fixed, values, values
        self.params = gtsam.LevenbergMarquardtParams()
        self.params.setMaxIterations(max_iterations)
        self.params.setRelativeErrorTol(1e-6)

    def motion(self, drift: float = 0.0):
        """The priors and the odometry factors, each turn ``Δθ + c d`` for the heading drift ``c``."""
        import gtsam

        fg = gtsam.NonlinearFactorGraph(self.fixed)
        X = self.X
        for k, d, dth, noise in self.odometry:
            turn = dth + drift * d
            step = gtsam.Pose2(d * np.cos(turn / 2), d * np.sin(turn / 2), turn)
            fg.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), step, noise))
        return fg

    def graph(self, scale: float = 1.0, bias: float = 0.0, drift: float = 0.0, inflate: float = 0.0):
        """:meth:`motion` and the ranges calibrated, ``(r − β)/k`` with noise ``σ/k`` (the same whitened
        residual as ``r − (kρ + β)`` with noise ``σ``); ``inflate``: a floor on ``σ`` [m] (the warm start)."""
        import gtsam

        fg = self.motion(drift)
        for pose, beacon, r, offset, gain, std, robust in self.ranges:
            k = gain * scale
            noise = gtsam.noiseModel.Isotropic.Sigma(1, max(std, inflate) / k)
            if robust is not None:
                noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(float(robust)), noise)
            fg.add(gtsam.RangeFactor2D(pose, beacon, (r - offset - bias) / k, noise))
        return fg

    def solve(self, scale: float = 1.0, bias: float = 0.0, drift: float = 0.0, inflate: float = 0.0) -> dict:
        """Minimise over poses (and beacons) for this calibration (:meth:`graph`); warm-started."""
        import gtsam

        fg = self.graph(scale, bias, drift, inflate)
        e0 = fg.error(self.initial_values)
        opt = gtsam.LevenbergMarquardtOptimizer(fg, self.values, self.params)
        self.values = opt.optimize()
        return {"values": self.values, "error": fg.error(self.values), "error_initial": e0,
                "iterations": opt.iterations()}

    def result(self, solution: dict, calibration: dict, seconds: float) -> BatchResult:
        v = solution["values"]
        pos = np.array([[v.atPose2(self.X(k)).x(), v.atPose2(self.X(k)).y()] for k in range(self.frames)])
        beacons = {n: np.asarray(v.atPoint2(key)) for n, key in self.keys.items() if n.startswith("beacon_")}
        return BatchResult(pos, beacons, calibration.get("bias"), calibration.get("scale"), calibration.get("drift"),
                           solution["iterations"], float(solution["error_initial"]), float(solution["error"]), seconds)
