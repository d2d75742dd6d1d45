"""Recursive estimation on GTSAM: one incremental fixed-lag smoother per estimator.

Per step an estimator adds its new state, a process factor to the previous state and one
``gtsam.CustomFactor`` per incident interconnection whose inputs are available. The other
inputs of an interconnection are bound to their current values and their uncertainty is folded
into the factor's noise (:func:`wtfg.interconnection.folded_noise`), so each estimator sees only
its own variables: estimation is decentralised and asynchronous.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch

from wtfg.belief import Belief
from wtfg.components import RecursiveEstimator
from wtfg.interconnection import Interconnection
from wtfg.surrogate import predict


class EstimationError(RuntimeError):
    """An estimator update failed (ill-posed system, non-finite result)."""


@dataclass(frozen=True)
class BoundFactor:
    """One interconnection's evidence for one estimator in one step.

    Attributes:
        interconnection: the AI.
        slot: index of this estimator among the AI's inputs.
        values: ``(1, n_k)`` value of every input (``values[slot]`` is replaced by the state).
        noise: ``(m, m)`` effective covariance (own noise plus folded input uncertainty).
    """

    interconnection: Interconnection
    slot: int
    values: tuple[torch.Tensor, ...]
    noise: torch.Tensor
    linearized: tuple[torch.Tensor, torch.Tensor] | None = None
    """Optional ``(residual (1, m), Jacobian w.r.t. the state (1, m, n))`` at ``values``: GTSAM's
    first linearisation, at the predicted state, reuses it instead of calling back into torch."""
    frozen: bool = False
    """The factor is the linear one ``r + H (x - x_lin)`` of ``linearized`` (a consider factor,
    :mod:`wtfg.correlations`: its Jacobian and noise are not the interconnection's own)."""


def gaussian_covariance(cov: np.ndarray):
    """GTSAM's Gaussian noise model of the covariance ``cov``, exactly.

    ``gtsam.noiseModel.Gaussian.Covariance(cov)`` is "smart" by default: a matrix whose off-diagonal
    entries are below 1e-9 *in absolute value* becomes a diagonal (or isotropic) model, which drops
    every correlation of a small covariance (positions known to a millimetre have variances of 1e-6,
    and correlations of 1e-3 vanish). Here a diagonal model is used only where ``cov`` is diagonal.
    """
    import gtsam

    cov = np.asarray(cov, dtype=float)
    if not np.any(cov - np.diag(np.diag(cov))):
        return gtsam.noiseModel.Diagonal.Variances(np.diag(cov).copy())
    return gtsam.noiseModel.Gaussian.Covariance(cov, False)


def _unary_error(ic: Interconnection, slot: int, values: list, this, v, H, cached=None):
    x_np = v.atVector(this.keys()[0])
    if cached is not None and np.array_equal(x_np, cached[0]):
        if H is not None:
            H[0] = cached[2]
        return cached[1]
    x = torch.from_numpy(x_np).unsqueeze(0)
    args = list(values)
    args[slot] = x
    with torch.no_grad():
        if H is None:
            return ic.residual(*args)[0].numpy()
        r, jac = ic.linearize(*args)
        H[0] = jac[slot][0].numpy()
    return r[0].numpy()


def _linear_error(x_lin: np.ndarray, r: np.ndarray, J: np.ndarray, this, v, H):
    if H is not None:
        H[0] = J
    return r + J @ (v.atVector(this.keys()[0]) - x_lin)


def _process_error(spec: RecursiveEstimator, controls: list, this, v, H):
    keys = this.keys()
    x_prev = torch.from_numpy(v.atVector(keys[0])).unsqueeze(0)
    x = v.atVector(keys[1])
    with torch.no_grad():
        pred = spec.process.predict(x_prev, *controls)[0].numpy()
        if H is not None:
            F = spec.process.jacobians(x_prev, *controls)[0][0].numpy()
            H[0] = -F
            H[1] = np.eye(spec.dim)
    return x - pred


def _finite_at(f: BoundFactor, x0: np.ndarray) -> bool:
    """Whether ``f``'s residual and Jacobian are finite with the state at ``x0``."""
    args = list(f.values)
    args[f.slot] = torch.from_numpy(x0).unsqueeze(0)
    try:
        with torch.no_grad():
            r = f.interconnection.residual(*args)
            J = f.interconnection.jacobians(*args)[f.slot]
    except Exception:  # noqa: BLE001 - a factor that raises is diagnosed by the error it raised
        return True
    return bool(torch.isfinite(r).all() and torch.isfinite(J).all())


class GtsamEstimator:
    """The running state of one :class:`RecursiveEstimator`: a GTSAM fixed-lag smoother.

    Args:
        spec: the estimator description (``lag``: a fixed-lag smoother of that many steps; ``None``: a filter).

    After each :meth:`update`, :attr:`relinearized` is the number of earlier states the smoother
    relinearised in it (always 0 for a filter, whose update is exactly the twin's).
    """

    def __init__(self, spec: RecursiveEstimator):
        import gtsam  # imported here so `import wtfg` stays light

        self._gtsam = gtsam
        self.spec = spec
        self._params = gtsam.ISAM2Params()
        self._params.setRelinearizeThreshold(0.1)
        self._params.relinearizeSkip = 1
        self.relinearized = 0
        # QR, not Cholesky: a broad prior next to a tiny process noise (a static quantity not yet
        # measured, prior variance / process noise >= ~1e7) is indefinite for Cholesky.
        self._params.setFactorization("QR")
        self._q_noise = gaussian_covariance(spec.Q.numpy())
        self._noise_cache: dict[str, tuple[bytes, object]] = {}
        self.reset()

    @property
    def name(self) -> str:
        return self.spec.name

    def reset(self, prior: Belief | None = None) -> None:
        """Restart from ``prior`` (default: the spec's prior)."""
        self.step = 0
        self._key = 0
        self.belief = self.spec.prior if prior is None else prior
        self._anchor(self.belief)

    def restore(self, belief: Belief) -> None:
        """Undo the last update: restart from ``belief`` (the one before it), one step back."""
        self.step -= 1
        self.belief = belief
        self._anchor(belief)

    def _anchor(self, belief: Belief) -> None:
        gtsam = self._gtsam
        self._smoother = gtsam.IncrementalFixedLagSmoother(float(self.spec.lag or 1), self._params)
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.FixedLagSmootherKeyTimestampMap()
        mean, cov = belief.numpy()
        graph.add(gtsam.PriorFactorVector(self._key, mean, gaussian_covariance(cov)))
        values.insert(self._key, mean)
        stamps.insert((self._key, float(self.step)))
        self._smoother.update(graph, values, stamps)
        self._since_anchor = 0
        self._points = {self._key: mean}  # linearisation point of every state in the window

    def predict_mean(self, controls: Sequence[torch.Tensor]) -> torch.Tensor:
        """``(n,)`` the motion model applied to the current mean."""
        with torch.no_grad():
            return predict(self.spec, self.belief, controls, cov=False)[0]

    def update(
        self, controls: Sequence[torch.Tensor], factors: Sequence[BoundFactor], *, predicted: torch.Tensor | None = None
    ) -> Belief:
        """Advance one step: process factor with ``controls``, then the bound factors.

        Factors that offer a native GTSAM equivalent (``gtsam_factor``, e.g. linear process
        models and direct measurements) use it; the others become ``gtsam.CustomFactor``s
        calling their torch residual.

        Args:
            controls: ``(c_k,)`` value of each action driving the process model.
            factors: the interconnections' evidence available this step (may be empty).
            predicted: ``(n,)`` :meth:`predict_mean` of these controls, if already at hand.

        Returns:
            the belief over the new state (mean and marginal covariance).
        """
        gtsam = self._gtsam
        if self.spec.lag is None:
            if self._since_anchor:  # a filter: every update from the last marginal
                self._anchor(self.belief)
        elif self._since_anchor >= self.spec.reanchor_every:
            self._anchor(self.belief)
        prev, key = self._key, self._key + 1
        u = [c.detach().reshape(1, -1) for c in controls]
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.FixedLagSmootherKeyTimestampMap()
        q_noise = self._process_noise(u)
        native = self.spec.process.gtsam_factor(prev, key, u, q_noise)
        if native is None:
            native = gtsam.CustomFactor(q_noise, [prev, key], partial(_process_error, self.spec, u))
        graph.add(native)
        for f in factors:
            noise = self._noise_model(f)
            if f.frozen:
                r, J = f.linearized
                graph.add(gtsam.CustomFactor(noise, [key], partial(_linear_error, f.values[f.slot][0].numpy(),
                                                                   r[0].numpy(), J[0].numpy())))
                continue
            native = f.interconnection.gtsam_factor(key, f.slot, f.values, noise)
            if native is None:
                cached = None
                if f.linearized is not None:
                    r, J = f.linearized
                    cached = (f.values[f.slot][0].numpy(), r[0].numpy(), J[0].numpy())
                error = partial(_unary_error, f.interconnection, f.slot, list(f.values), cached=cached)
                native = gtsam.CustomFactor(noise, [key], error)
            graph.add(native)
        x0 = (self.predict_mean(u) if predicted is None else predicted).reshape(-1).numpy()
        values.insert(key, x0)
        stamps.insert((key, float(self.step + 1)))
        try:
            self._smoother.update(graph, values, stamps)
            self.relinearized = 0 if self.spec.lag is None else self._moved(key, x0)
            mean = self._smoother.calculateEstimateVector(key)
            cov = self._smoother.marginalCovariance(key)
        except RuntimeError as err:
            self._anchor(self.belief)  # the smoother holds the failed step: restart from the last good belief
            raise EstimationError(self._describe_failure(factors, err, x0)) from err
        if not (np.isfinite(mean).all() and np.isfinite(cov).all()):
            self._anchor(self.belief)
            raise EstimationError(self._describe_failure(factors, "non-finite estimate", x0))
        self._key, self.step = key, self.step + 1
        self._since_anchor += 1
        self.belief = Belief(torch.from_numpy(mean.copy()), torch.from_numpy(0.5 * (cov + cov.T)))
        return self.belief

    @property
    def window(self) -> int:
        """How many updates back the smoother still holds a state: :meth:`smoothed` answers for
        ``back`` in ``0 … window`` (0 for a filter; fewer than ``lag`` just after a restart)."""
        if self.spec.lag is None:
            return 0
        return len(self._points) - 1  # the window's states, the current one included

    @property
    def restarts_next(self) -> bool:
        """Whether the next update restarts the smoother from its latest marginal, dropping the
        window's earlier states (their :meth:`smoothed` estimates are final now)."""
        return self.spec.lag is None or self._since_anchor >= self.spec.reanchor_every

    def smoothed(self, back: int) -> Belief:
        """The smoother's present estimate of the state ``back`` updates before the latest (0: the
        current belief): with the readings that came after it inside the window, a fixed-lag
        smoothed estimate delayed by ``back`` steps. ``back`` must be at most :attr:`window`."""
        if back == 0:
            return self.belief
        if not 0 < back <= self.window:
            raise ValueError(f"estimator '{self.name}': smoothed({back}) is outside the smoother's window, which "
                             f"holds the last {self.window} states (lag {self.spec.lag}; fewer just after a restart)")
        key = self._key - back
        mean = self._smoother.calculateEstimateVector(key)
        cov = self._smoother.marginalCovariance(key)
        return Belief(torch.from_numpy(mean.copy()), torch.from_numpy(0.5 * (cov + cov.T)))

    def _moved(self, key: int, x0: np.ndarray) -> int:
        """How many earlier states the last update relinearised: those whose linearisation point is no
        longer the one recorded (the new state ``key`` starts at ``x0``)."""
        point = self._smoother.getLinearizationPoint()
        moved, kept = 0, {}
        for k, x in self._points.items():
            if point.exists(k):
                now = point.atVector(k)
                moved += now.tobytes() != x.tobytes()  # bit-identical unless relinearised (cheaper than array_equal)
                kept[k] = now
        kept[key] = x0
        self._points = kept
        return moved

    def _process_noise(self, u: list[torch.Tensor]):
        with torch.no_grad():
            Q = self.spec.process.noise(self.belief.mean.unsqueeze(0), *u)
        if Q is None:
            return self._q_noise
        return self._gaussian(
            Q, f"the process model {type(self.spec.process).__name__} gives a process noise for controls "
            f"{[c.numpy().tolist() for c in u]} that", "Add a floor to its noise()."
        )

    def _gaussian(self, cov: torch.Tensor, what: str, fix: str):
        """A GTSAM Gaussian noise model, after checking ``cov`` is positive definite (GTSAM does not)."""
        S = cov.detach().numpy()
        try:
            np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise EstimationError(
                f"estimator '{self.name}': {what} is not positive definite (eigenvalues {np.linalg.eigvalsh(S)}). {fix}"
            ) from None
        return gaussian_covariance(S)

    def _noise_model(self, f: BoundFactor):
        """The factor's GTSAM noise model (the last one per interconnection is kept: a sensor's constant
        noise is checked and built once)."""
        S = f.noise.detach().numpy()
        name = f.interconnection.name
        cached = self._noise_cache.get(name)
        if cached is not None and cached[0] == S.tobytes():
            return cached[1]
        gtsam = self._gtsam
        model = self._gaussian(
            f.noise, f"interconnection '{f.interconnection.name}' has a noise covariance that",
            "Give the interconnection a noise, or its sensor a noise.",
        )
        if f.interconnection.robust is not None:
            huber = gtsam.noiseModel.mEstimator.Huber.Create(float(f.interconnection.robust))
            model = gtsam.noiseModel.Robust.Create(huber, model)
        self._noise_cache[name] = (S.tobytes(), model)
        return model

    def _describe_failure(self, factors, err, x0: np.ndarray) -> str:
        names = ["process"] + [f"interconnection '{f.interconnection.name}'" for f in factors]
        bad = [f for f in factors if not _finite_at(f, x0)]
        extreme = {n: v[0].tolist() for f in bad for n, v, k in zip(f.interconnection.inputs, f.values, range(99))
                   if k != f.slot and v is not None and not bool((torch.isfinite(v) & (v.abs() < 1e100)).all())}
        cause = (
            f"interconnection {', '.join(repr(f.interconnection.name) for f in bad)} returns a non-finite residual or "
            "Jacobian at the predicted state: fix that factor or its inputs."
            if bad else
            "The system is ill-posed: check that these factors constrain the state and that their noise "
            "is positive definite."
        )
        if extreme:
            cause += (f" Its inputs {extreme} are not finite or beyond 1e100: check that reading, or the estimate "
                      "it comes from (an outlier past an ungated interconnection?).")
        return (
            f"estimator '{self.name}' (dim {self.spec.dim}) could not be updated at step {self.step + 1}: "
            f"{err}. Factors in this update: {', '.join(names)}. {cause}"
        )

    @property
    def factor_count(self) -> int:
        """Number of live (non-marginalised) factors inside the smoother."""
        graph = self._smoother.getFactors()
        return sum(1 for i in range(graph.size()) if graph.at(i) is not None)

    @property
    def factor_slots(self) -> int:
        """Size of the smoother's factor array, marginalised slots included."""
        return self._smoother.getFactors().size()

    @property
    def variable_count(self) -> int:
        return self._smoother.calculateEstimate().size()


class SmoothedTrack:
    """Each step's estimate of one estimator once ``delay`` later steps have been fused: the
    fixed-lag smoothed trajectory, a recursive estimate delayed by ``delay`` steps.

    Call it after every step of the graph (e.g. as :func:`wtfg.loop.run`'s ``on_step``) and
    :meth:`finish` after the last; :attr:`beliefs` then holds one :class:`Belief` per step. Where
    the smoother restarts from its latest marginal (``reanchor_every``) the states still in its
    window are taken as they are then, with fewer than ``delay`` later steps; the same for the
    last ``delay`` steps of the run.

    Args:
        estimator: a :class:`GtsamEstimator` (``world.estimators[name]``) whose ``lag`` is at least ``delay``.
        delay: the number of later steps each estimate waits for (0: the filter's own estimates).

    Example:
        >>> import wtfg
        >>> from wtfg.factors import DirectMeasurement
        >>> g = wtfg.Graph().add(wtfg.RecursiveEstimator("x", 1, ([0.0], [1.0]), lag=3), wtfg.Sensor("z", 1, 0.1),
        ...                      DirectMeasurement("fix", "x", "z", 1))
        >>> world = g.build()
        >>> track = SmoothedTrack(world.estimators["x"], delay=2)
        >>> filtered = []
        >>> for z in (1.0, 1.2, 0.9, 1.1):
        ...     filtered.append(round(float(world.step({"z": [z]}, {}, gradients=False).beliefs["x"].mean[0]), 3))
        ...     track()
        >>> track.finish()
        >>> filtered[0], [round(float(b.mean[0]), 3) for b in track.beliefs]  # the track waits for 2 more readings
        (0.909, [1.0, 1.024, 1.024, 1.024])
    """

    def __init__(self, estimator: GtsamEstimator, delay: int):
        lag = estimator.spec.lag or 0
        if not 0 <= delay <= lag:
            raise ValueError(f"SmoothedTrack: delay {delay} steps needs an estimator whose smoother holds that many "
                             f"(lag >= {delay}); '{estimator.name}' has lag {estimator.spec.lag}: raise its lag")
        self.estimator, self.delay = estimator, int(delay)
        self.beliefs: list[Belief | None] = []

    def __call__(self, *_) -> None:
        """Record after one step (any arguments, e.g. ``on_step``'s frame and result, are ignored)."""
        self.beliefs.append(None)
        est, t = self.estimator, len(self.beliefs) - 1
        if est.restarts_next:
            self._take_window(t)
        elif self.delay <= est.window:
            self.beliefs[t - self.delay] = est.smoothed(self.delay)

    def finish(self) -> None:
        """Take the last steps' estimates as the smoother holds them at the end."""
        if self.beliefs:
            self._take_window(len(self.beliefs) - 1)

    def _take_window(self, t: int) -> None:
        for back in range(min(self.estimator.window, self.delay, t) + 1):
            self.beliefs[t - back] = self.estimator.smoothed(back)
