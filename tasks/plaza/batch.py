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
- the range bias (when the graph estimates it): profiled out. GTSAM has no biased range factor,
  and a ``gtsam.CustomFactor`` is no way out: the Python wrapper hands each call a copy of all
  values, so a few thousand of them make the batch quadratic (3 minutes on Plaza1). The bias is
  one scalar, so the joint minimum is ``min_β [½ (β − μ)²/σ² + min_x E(x; r − β)]``: a bounded
  scalar search over ``β`` whose every evaluation is a native batch on the debiased ranges,
  warm-started from the previous one.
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


@dataclass
class BatchResult:
    positions: np.ndarray  # (F, 2) per frame
    beacons: dict
    bias: float | None
    iterations: int
    error_initial: float
    error_final: float
    seconds: float


def _body_to_world(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def batch_smooth(graph, driver: PlazaDriver, initial: np.ndarray, *, max_iterations: int = 50,
                 bias_tolerance: float = 1e-3) -> BatchResult:
    """Batch-smooth the whole run of ``driver`` with the models of ``graph`` (a :class:`wtfg.Graph`).

    Args:
        initial: ``(F, 3)`` initial poses per frame (dead reckoning).
        max_iterations: Levenberg–Marquardt iterations per solve.
        bias_tolerance: [m] the accuracy of the profiled range bias.
    """
    from scipy.optimize import minimize_scalar

    from wtfg.components import RecursiveEstimator

    t0 = time.perf_counter()
    estimators = graph.of_kind(RecursiveEstimator)
    problem = _Problem(graph, driver, initial, max_iterations)
    if "bias" not in estimators:
        solution = problem.solve(0.0)
        return problem.result(solution, None, time.perf_counter() - t0)
    mean, cov = (float(a.reshape(-1)[0]) for a in estimators["bias"].prior.numpy())
    std = math.sqrt(cov)

    def objective(beta: float) -> float:
        return 0.5 * (beta - mean) ** 2 / cov + problem.solve(beta)["error"]

    found = minimize_scalar(objective, bounds=(mean - 4 * std, mean + 4 * std), method="bounded",
                            options={"xatol": bias_tolerance})
    solution = problem.solve(float(found.x))
    return problem.result(solution, float(found.x), time.perf_counter() - t0)


class _Problem:
    """The native factor graph of one run, for any value of the (profiled) range bias."""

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
        T0 = _body_to_world(mean[2]).T
        fixed.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*mean), gauss(T0 @ cov @ T0.T)))
        by_sensor = {s: [ic for ic in ics if s in ic.inputs] for s in sensors}
        zero = torch.zeros(1, 2, dtype=_T)
        self.ranges = []  # (pose key, beacon key, range, offset, noise)
        self.frames = 0
        for k, frame in enumerate(driver.frames()):
            self.frames += 1
            values.insert(X(k), gtsam.Pose2(*initial[k]))
            if k > 0:
                u = torch.as_tensor(frame.actions[ACTION], dtype=_T).reshape(1, 2) if ACTION in frame.actions else zero
                with torch.no_grad():
                    Q = model.noise(torch.from_numpy(initial[k - 1]).unsqueeze(0), u).numpy() + robot.Q.numpy()
                d, dth = u[0].tolist()
                T = _body_to_world(initial[k, 2]).T
                step = gtsam.Pose2(d * np.cos(dth / 2), d * np.sin(dth / 2), dth)
                fixed.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), step, gauss(T @ Q @ T.T)))
            for s, z in frame.measurements.items():
                for ic in by_sensor[s]:
                    noise = gauss(sensors[s].cov.numpy() + ic.noise_cov().numpy())
                    if ic.robust is not None:
                        huber = gtsam.noiseModel.mEstimator.Huber.Create(float(ic.robust))
                        noise = gtsam.noiseModel.Robust.Create(huber, noise)
                    beacon = keys[ic.inputs[2] if ic.has_beacon else ic.name]
                    offset = 0.0 if ic.has_bias else ic.offset
                    self.ranges.append((X(k), beacon, float(np.asarray(z).reshape(-1)[0]), offset, noise))
        self.fixed, self.values, self.initial_values = fixed, values, values
        self.params = gtsam.LevenbergMarquardtParams()
        self.params.setMaxIterations(max_iterations)
        self.params.setRelativeErrorTol(1e-6)

    def solve(self, bias: float) -> dict:
        """Minimise over poses (and beacons) with the ranges debiased by ``bias``; warm-started."""
        import gtsam

        fg = gtsam.NonlinearFactorGraph(self.fixed)
        for pose, beacon, r, offset, noise in self.ranges:
            fg.add(gtsam.RangeFactor2D(pose, beacon, r - offset - bias, noise))
        e0 = fg.error(self.initial_values)
        opt = gtsam.LevenbergMarquardtOptimizer(fg, self.values, self.params)
        self.values = opt.optimize()
        return {"values": self.values, "error": fg.error(self.values), "error_initial": e0,
                "iterations": opt.iterations()}

    def result(self, solution: dict, bias: float | None, seconds: float) -> BatchResult:
        v = solution["values"]
        pos = np.array([[v.atPose2(self.X(k)).x(), v.atPose2(self.X(k)).y()] for k in range(self.frames)])
        beacons = {n: np.asarray(v.atPoint2(key)) for n, key in self.keys.items() if n.startswith("beacon_")}
        return BatchResult(pos, beacons, bias, solution["iterations"], float(solution["error_initial"]),
                           float(solution["error"]), seconds)
