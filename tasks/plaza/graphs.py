"""The Plaza graphs, built from :mod:`wtfg.factors` only.

* ``localisation``: one estimator ``robot`` (planar pose) driven by the ``odometry`` action
  through :class:`~wtfg.factors.PlanarOdometry`; one :class:`~wtfg.factors.BeaconRange` per
  beacon with the surveyed position as a constant of the factor (no beacon estimators).
* ``slam``: a static 2-D estimator ``beacon_<id>`` per beacon, initialised from the first ranges
  and dead reckoning (:func:`initial_beacons`); each range updates both robot and beacon.
* ``scale=True`` (the default of ``localisation``): a static scalar estimator ``scale`` that every
  range factor reads and updates, ``r = k ‖b − p‖ + v``. Otherwise the scale is the known
  ``PlazaConfig.range_gain``, 1.07 as measured: the default of ``slam``, where an estimated scale
  trades against the estimated beacons (on Plaza1 it settles at 0.995 and the RMSE is 2.47 m,
  against 0.56 m with the known scale).
* ``bias=True``: a static scalar estimator ``bias``, an additive range offset ``r = ρ + β + v``.
* ``PlazaConfig.heading_drift`` (on by default): the robot's state is ``(x, y, θ, c)``, with ``c``
  a steady heading drift of the odometry [rad/m] (:class:`~wtfg.factors.PlanarOdometry`
  ``heading_drift``). Plaza2's odometry heading falls behind by a steady 1.4 mrad per metre
  against the ground-truth track; the estimators find 1.55 mrad/m (recursive and batch alike).

**The range model, measured.** Against the ground truth the radios' ranges are ``1.070 ρ`` on
Plaza1 and ``1.069–1.071 ρ`` on Plaza2, for every beacon (a least-squares fit of ``r = a + kρ``
gives ``a`` within ±0.1 m): a scale error, not an offset. With the scale removed what is left is
white (lag correlations below 0.03 at every lag from 1 to 100 s, where the additive-offset
residual keeps 0.75 at one second: the offset model's error grows with the distance, so it
repeats), Gaussian (excess kurtosis 0.03–0.05, none beyond 3.5 σ) and of std 0.54 / 0.56 m:
``range_std`` 0.55. The scale estimator finds 1.070 / 1.071 from its prior ``1 ± 0.1``.

**Odometry noise, tuned.** The distance and drift scales are process noise, not physics: chosen on
Plaza1's ground truth (NEES of the position in its band, ``wtfg.consistency.nees_stats``) from a
grid of ``distance_scale`` ∈ {0.02, 0.05, 0.1, 0.2}, ``turn_scale`` ∈ {0.05, 0.2}, ``drift`` ∈ {0.01,
0.03, 0.1}; Plaza2 is the held-out check. The ranges' predictive likelihood (no ground truth)
prefers less odometry noise (0.1, 0.01) and an overconfident position; ground truth decides.

All range factors use a Huber noise model (``robust=``) and the innovation gate: ranges can have
outliers (the recorded ones have none beyond 4 σ once calibrated).

**The lag.** Every estimator is a fixed-lag smoother of ``PlazaConfig.lag`` frames (25): its current
estimate is the filter's (the same at lag 5, 25 or 100 to the millimetre), and the estimate of a
frame once 25 later ones are fused, the smoothed track (:class:`wtfg.estimation.SmoothedTrack`,
``wtfg estimate plaza`` reports both), is the recursive estimate that comes within 1.2× of the
batch smoothing: a filter's estimate cannot use the ranges that come after it, the batch does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from wtfg.factors import BeaconRange, PlanarOdometry
from wtfg.tasks.plaza.data import PlazaDataset
from wtfg.tasks.plaza.driver import ACTION, range_sensor

from wtfg.components import Action, RecursiveEstimator, Sensor
from wtfg.config import option
from wtfg.graph import Graph

GRAPHS = ("localisation", "slam")




@dataclass(frozen=True)
class PlazaConfig:
    """Noise and initialisation of the Plaza graphs (each one a ``wtfg estimate plaza`` option)."""

    range_std: float = option(0.55, "white range noise [m] of the calibrated ranges (measured: 0.54 and 0.56 m "
                                    "once the 1.07 scale is removed; 3 m covers the uncalibrated error)")
    huber: float = option(2.0, "Huber threshold of the range factors [standard deviations]")
    gate: float = option(0.999, "χ² innovation gate of the range factors (0: no gate)")
    distance_scale: float = option(0.2, "odometry: relative error of the travelled distance per reading "
                                        "(tuned on Plaza1's ground truth, see the module docstring)")
    turn_scale: float = option(0.05, "odometry: relative error of the heading change")
    drift: float = option(0.03, "odometry: heading error per metre driven [rad/m] (tuned on Plaza1)")
    start_std: float = option(0.05, "prior std of the start position [m] (ground truth)")
    start_heading_std: float = option(0.02, "prior std of the start heading [rad]")
    heading_drift: bool = option(True, "estimate a steady heading drift of the odometry [rad/m] in the robot's "
                                       "state (PlanarOdometry heading_drift)")
    heading_drift_std: float = option(0.005, "prior std of the heading drift [rad/m]")
    bias_prior: float = option(0.0, "prior mean of the range bias [m]")
    bias_std: float = option(3.0, "prior std of the range bias [m]")
    scale_prior: float = option(1.0, "prior mean of the range scale (measured range / distance)")
    scale_std: float = option(0.1, "prior std of the range scale")
    range_gain: float = option(1.07, "the known range scale where it is not estimated (--no-scale, and SLAM's "
                                     "default): the Plaza radios' calibration, measured on both datasets")
    beacon_std: float = option(5.0, "SLAM: prior std of a beacon initialised from the ranges [m]")
    init_distance: float = option(50.0, "SLAM: metres driven whose ranges and dead reckoning initialise the beacons")
    lag: int = option(25, "fixed-lag smoother lag [frames]; the smoothed track waits this long for each estimate")


def odometry_model(config: PlazaConfig) -> PlanarOdometry:
    return PlanarOdometry(ACTION, distance_scale=config.distance_scale, turn_scale=config.turn_scale,
                          drift=config.drift, heading_drift=config.heading_drift)


def dead_reckoning(dataset: PlazaDataset, model: PlanarOdometry | None = None) -> np.ndarray:
    """``(N + 1, 3)`` poses integrated from the odometry with the process model, from the start pose."""
    model = model or PlanarOdometry(ACTION)
    x = torch.as_tensor(model.state(dataset.start_pose), dtype=torch.float64).reshape(1, -1)
    u = torch.as_tensor(dataset.odometry[:, 1:3], dtype=torch.float64)
    out = [x[0]]
    with torch.no_grad():
        for k in range(len(u)):
            x = model.predict(x, u[k : k + 1])
            out.append(x[0])
    return torch.stack(out).numpy()[:, :3]


def _trilaterate(points: np.ndarray, ranges: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, float]:
    """Gauss–Newton least squares ``min Σ (r_i − ‖b − p_i‖)²`` over ``b``; returns ``b`` and the rms."""
    b = np.asarray(guess, dtype=float).copy()
    for _ in range(100):
        v = b - points
        rho = np.maximum(np.linalg.norm(v, axis=1), 1e-6)
        res = ranges - rho
        J = v / rho[:, None]  # ∂ρ/∂b
        step = np.linalg.solve(J.T @ J + 1e-6 * np.eye(2), J.T @ res)
        b = b + np.clip(step, -10.0, 10.0)
        if np.linalg.norm(step) < 1e-9:
            break
    rho = np.linalg.norm(b - points, axis=1)
    return b, float(np.sqrt(np.mean((ranges - rho) ** 2)))


def initial_beacons(dataset: PlazaDataset, distance: float = 100.0, model: PlanarOdometry | None = None,
                    gain: float = 1.0) -> dict:
    """Beacon id → ``(2,)`` position from the ranges and dead reckoning of the first ``distance`` metres driven.

    Least squares over the ranges to each beacon, divided by the range scale ``gain`` (a bias is
    ignored: it lands in the beacon prior's spread), started from guesses on a circle of the median
    range around the path; of the solutions (the path's mirror images among them) the one with the
    smallest residual wins.
    """
    path = dead_reckoning(dataset, model)
    times = np.concatenate(([dataset.start_time], dataset.odometry[:, 0]))
    travelled = np.concatenate(([0.0], np.cumsum(dataset.odometry[:, 1])))
    end = times[min(np.searchsorted(travelled, distance), len(times) - 1)]
    out = {}
    for b in dataset.beacons:
        rows = dataset.ranges[dataset.ranges[:, 2] == b]
        window = rows[rows[:, 0] <= end]
        if len(window) < 20:
            window = rows[:20]
        if len(window) < 3:
            raise ValueError(f"{dataset.name}: only {len(window)} ranges to beacon {b}: cannot initialise it")
        pts = np.column_stack((np.interp(window[:, 0], times, path[:, 0]), np.interp(window[:, 0], times, path[:, 1])))
        ranges = window[:, 3] / gain
        centre, r = pts.mean(axis=0), float(np.median(ranges))
        best = None
        for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            pos, rms = _trilaterate(pts, ranges, centre + r * np.array([np.cos(a), np.sin(a)]))
            if best is None or rms < best[1] - 1e-6:
                best = (pos, rms)
        out[b] = best[0]
    return out


def build_graph(dataset: PlazaDataset, kind: str = "localisation", *, bias: bool = False, scale: bool | None = None,
                config: PlazaConfig | None = None, beacons: dict | None = None) -> Graph:
    """The graph ``kind`` (``"localisation"`` or ``"slam"``), with a bias estimator if ``bias``.

    Args:
        beacons: SLAM: initial beacon positions (default :func:`initial_beacons`).
    """
    config = config or PlazaConfig()
    if kind not in GRAPHS:
        raise ValueError(f"unknown graph '{kind}': choose one of {GRAPHS}")
    if scale is None:  # estimated where the beacons are known, the calibration where they are estimated
        scale = kind == "localisation"
    model = odometry_model(config)
    start = dataset.start_pose
    g = Graph().add(
        Action(ACTION, 2),
        RecursiveEstimator("robot", model.dim,
                           prior=(model.state(start),
                                  [config.start_std**2] * 2 + [config.start_heading_std**2]
                                  + [config.heading_drift_std**2] * (model.dim - 3)),
                           process=model, process_noise=[1e-8] * 3 + [1e-14] * (model.dim - 3), lag=config.lag),
    )
    if bias:
        g.add(RecursiveEstimator("bias", 1, prior=([config.bias_prior], [config.bias_std**2]),
                                 process_noise=1e-10, lag=config.lag))
    if scale:
        g.add(RecursiveEstimator("scale", 1, prior=([config.scale_prior], [config.scale_std**2]),
                                 process_noise=1e-10, lag=config.lag))
    if kind == "slam":
        gain = config.scale_prior if scale else config.range_gain
        beacons = initial_beacons(dataset, config.init_distance, model, gain) if beacons is None else beacons
    for b, pos in dataset.beacons.items():
        sensor = range_sensor(b)
        g.add(Sensor(sensor, 1, noise=config.range_std**2))
        where = {"position": pos}
        if kind == "slam":
            g.add(RecursiveEstimator(f"beacon_{b}", 2, prior=(beacons[b], [config.beacon_std**2] * 2),
                                     process_noise=1e-10, lag=config.lag))
            where = {"beacon": f"beacon_{b}"}
        g.add(BeaconRange(f"ranging_{b}", "robot", sensor, bias="bias" if bias else None,
                          scale="scale" if scale else None, gain=1.0 if scale else config.range_gain,
                          robust=config.huber,
                          gate=config.gate or None, **where))
    return g
