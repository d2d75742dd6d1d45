"""The offline bound: GTSAM batch smoothing (Levenberg–Marquardt) of the same factors.

One pose variable per frame, as in the recursive run: a process factor between consecutive
poses (the :class:`~wtfg.factors.PlanarOdometry` model with its motion-dependent noise,
evaluated on dead reckoning), a range factor per range (the graph's
:class:`~wtfg.factors.BeaconRange` with the sensor's noise and the same Huber model), and for
SLAM / bias one variable per beacon / one for the bias with the recursive estimators' priors.
Every factor is a ``gtsam.CustomFactor`` calling the same torch residuals and analytic
Jacobians as the recursive estimators — no second implementation of the maths.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from wtfg.tasks.plaza.driver import ACTION, PlazaDriver

_T = torch.float64


@dataclass
class BatchResult:
    positions: np.ndarray  # (F, 2) per frame
    beacons: dict
    bias: float | None
    iterations: int
    error_initial: float
    error_final: float
    seconds: float


def _process_error(model, u, this, values, H):
    k0, k1 = this.keys()
    x0 = torch.from_numpy(values.atVector(k0)).unsqueeze(0)
    x1 = values.atVector(k1)
    with torch.no_grad():
        pred = model.predict(x0, u)[0].numpy()
        if H is not None:
            H[0] = -model.jacobians(x0, u)[0][0].numpy()
            H[1] = np.eye(3)
    return x1 - pred


def _ic_error(ic, template, slots, this, values, H):
    args = list(template)
    for slot, key in zip(slots, this.keys()):
        args[slot] = torch.from_numpy(values.atVector(key)).unsqueeze(0)
    with torch.no_grad():
        if H is None:
            return ic.residual(*args)[0].numpy()
        r, jac = ic.linearize(*args)
    for i, slot in enumerate(slots):
        H[i] = jac[slot][0].numpy()
    return r[0].numpy()


def batch_smooth(graph, driver: PlazaDriver, initial: np.ndarray, *, max_iterations: int = 30) -> BatchResult:
    """Batch-smooth the whole run of ``driver`` with the factors of ``graph`` (a :class:`wtfg.Graph`).

    Args:
        initial: ``(F, 3)`` initial poses per frame (dead reckoning).
    """
    import gtsam

    from wtfg.components import RecursiveEstimator, Sensor
    from wtfg.interconnection import Interconnection

    t0 = time.perf_counter()
    estimators = graph.of_kind(RecursiveEstimator)
    sensors = graph.of_kind(Sensor)
    ics = list(graph.of_kind(Interconnection).values())
    robot = estimators["robot"]
    model = robot.process
    X = lambda k: gtsam.symbol("x", k)  # noqa: E731
    static_keys = {n: gtsam.symbol("s", i) for i, n in enumerate(n for n in estimators if n != "robot")}
    fg, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    gauss = gtsam.noiseModel.Gaussian.Covariance
    for n, key in static_keys.items():
        mean, cov = estimators[n].prior.numpy()
        fg.add(gtsam.PriorFactorVector(key, mean, gauss(cov)))
        values.insert(key, mean)
    mean, cov = robot.prior.numpy()
    fg.add(gtsam.PriorFactorVector(X(0), mean, gauss(cov)))
    by_sensor = {s: [ic for ic in ics if s in ic.inputs] for s in sensors}
    zero = torch.zeros(1, 2, dtype=_T)
    frames = list(driver.frames())
    for k, frame in enumerate(frames):
        values.insert(X(k), initial[k])
        if k == 0:
            continue
        u = torch.as_tensor(frame.actions[ACTION], dtype=_T).reshape(1, 2) if ACTION in frame.actions else zero
        with torch.no_grad():
            Q = model.noise(torch.from_numpy(initial[k - 1]).unsqueeze(0), u).numpy()
        Q = Q + robot.Q.numpy()
        fg.add(gtsam.CustomFactor(gauss(Q), [X(k - 1), X(k)], _bind(_process_error, model, u)))
        for s, z in frame.measurements.items():
            for ic in by_sensor[s]:
                template, slots, keys = [], [], []
                for i, n in enumerate(ic.inputs):
                    if n == s:
                        template.append(torch.as_tensor(z, dtype=_T).reshape(1, -1))
                    else:
                        template.append(None)
                        slots.append(i)
                        keys.append(X(k) if n == "robot" else static_keys[n])
                noise = gauss(sensors[s].cov.numpy() + ic.noise_cov().numpy())
                if ic.robust is not None:
                    huber = gtsam.noiseModel.mEstimator.Huber.Create(float(ic.robust))
                    noise = gtsam.noiseModel.Robust.Create(huber, noise)
                fg.add(gtsam.CustomFactor(noise, keys, _bind(_ic_error, ic, template, slots)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-6)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
    e0 = fg.error(values)
    result = opt.optimize()
    pos = np.array([result.atVector(X(k))[:2] for k in range(len(frames))])
    beacons = {n: result.atVector(key) for n, key in static_keys.items() if n.startswith("beacon_")}
    bias = float(result.atVector(static_keys["bias"])[0]) if "bias" in static_keys else None
    return BatchResult(pos, beacons, bias, opt.iterations(), float(e0), float(fg.error(result)),
                       time.perf_counter() - t0)


def _bind(fn, *args):
    return lambda this, v, H: fn(*args, this, v, H)
