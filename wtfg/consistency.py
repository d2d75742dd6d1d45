"""Estimator consistency: NEES and NIS against their chi-square bounds, on recorded runs.

A consistent estimator of a ``d``-dimensional state reports a covariance that matches its actual
error. Two standard checks (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to
Tracking and Navigation*, ch. 5.4):

* the normalised estimation error squared, ``ε_t = e_tᵀ P_t⁻¹ e_t`` with ``e_t = x̂_t - x_t``
  (needs the ground truth ``x_t``), is ``χ²(d)`` per step;
* the normalised innovation squared of each measurement, ``q = νᵀ S⁻¹ ν`` with the innovation
  ``ν = z - h(x⁻)`` and ``S = H P⁻ Hᵀ + R`` on the *predicted* belief ``(x⁻, P⁻)``, is ``χ²(m)``
  for an ``m``-dimensional measurement (needs no ground truth).

The time average of ``N`` such terms of ``d_k`` degrees of freedom each is ``χ²(Σ d_k) / N`` when
the terms are independent, which gives the two-sided acceptance interval of
:func:`chi_square_check`. The innovations of a consistent filter are white, so the NIS interval
holds. Successive estimation errors are correlated, so the time-averaged NEES spreads wider than
that interval (``tests/test_consistency.py`` shows it on a consistent constant-velocity filter).
The NEES check that holds is the Monte-Carlo one: at each step, the NEES
averaged over ``R`` independent runs is ``χ²(R d) / R``; :func:`run_averaged_nees` gives the
fraction of steps where it lies inside its 95 % bounds.

In wtfg every interconnection is a residual ``h(x, v) = 0``; for the estimator at slot ``x`` the
innovation is ``ν = -h(x⁻, v)`` (``z - x⁻`` for a :class:`wtfg.factors.DirectMeasurement`), its
Jacobian ``H = ∂h/∂x`` at ``x⁻`` and ``R`` the folded noise
(:func:`wtfg.interconnection.folded_noise`): exactly the linearisation
:meth:`wtfg.AiconGraph.step` hands the GTSAM estimator (:class:`wtfg.estimation.BoundFactor`),
and ``P⁻ = F P Fᵀ + Q`` is the prediction of the torch twin (:func:`wtfg.surrogate.twin_update`).
:class:`UpdateRecorder` taps each estimator's update to collect them.

:func:`consistency_table` re-runs a graph's estimators on recorded runs with the measurement noise
scaled up (extra Gaussian noise on the recorded readings) and readings dropped at random
(seeded), and tabulates accuracy and both statistics per estimator.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from wtfg.belief import Belief
from wtfg.drivers import Frame
from wtfg.graph import AiconGraph, Graph

TruthFn = Callable[[Frame], Mapping[str, np.ndarray]]
"""``frame -> {estimator: true state (n,)}`` for the estimators whose truth the frame holds."""


def nees(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """``(T,)`` NEES ``eᵀ P⁻¹ e`` per step.

    Args:
        errors: ``(T, n)`` estimate minus truth.
        covs: ``(T, n, n)`` the estimator's covariance at each step.
    """
    errors, covs = np.asarray(errors, dtype=float), np.asarray(covs, dtype=float)
    if errors.ndim != 2 or covs.shape != (*errors.shape, errors.shape[1]):
        raise ValueError(f"nees: errors must be (T, n) and covs (T, n, n), got {errors.shape} and {covs.shape}")
    return np.einsum("fi,fij,fj->f", errors, np.linalg.inv(covs), errors)


def nis(innovation: np.ndarray, S: np.ndarray) -> float:
    """NIS ``νᵀ S⁻¹ ν`` of one measurement (``innovation (m,)``, ``S (m, m)``)."""
    innovation, S = np.asarray(innovation, dtype=float).reshape(-1), np.asarray(S, dtype=float)
    if S.shape != (innovation.size, innovation.size):
        raise ValueError(f"nis: S must be ({innovation.size}, {innovation.size}) for that innovation, got {S.shape}")
    return float(innovation @ np.linalg.solve(S, innovation))


@dataclass(frozen=True)
class ChiSquareCheck:
    """The time-averaged statistic of ``count`` chi-square terms against its acceptance interval.

    Attributes:
        mean: the average of the terms.
        expected: its consistent value, ``Σ d_k / N``.
        bounds: two-sided ``(1 - α)`` interval of the average, ``χ²_{α/2, 1-α/2}(Σ d_k) / N``.
        fraction_inside_95: fraction of terms inside their own two-sided 95 % bounds ``χ²(d_k)``.
        count: number of terms ``N`` (0: no interval, the other fields are NaN).
    """

    mean: float
    expected: float
    bounds: tuple[float, float]
    fraction_inside_95: float
    count: int

    @property
    def inside(self) -> bool:
        """Whether the average lies in its acceptance interval (False when there are no terms)."""
        return self.count > 0 and self.bounds[0] <= self.mean <= self.bounds[1]


def chi_square_check(values: Sequence[float], dofs: int | Sequence[int], *, alpha: float = 0.05) -> ChiSquareCheck:
    """Check chi-square distributed terms (NEES or NIS) against their bounds.

    Args:
        values: ``(N,)`` the terms.
        dofs: degrees of freedom of each term (one number for all, or ``(N,)``).
        alpha: the acceptance interval of the average covers ``1 - alpha``.
    """
    from scipy.stats import chi2

    v = np.asarray(values, dtype=float).reshape(-1)
    d = np.broadcast_to(np.asarray(dofs, dtype=float), v.shape)
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"chi_square_check: alpha must lie in (0, 1), got {alpha}")
    if v.size == 0:
        nan = float("nan")
        return ChiSquareCheck(nan, nan, (nan, nan), nan, 0)
    if (d <= 0).any():
        raise ValueError("chi_square_check: every term needs a positive number of degrees of freedom")
    n, total = v.size, float(d.sum())
    inside = (v >= chi2.ppf(0.025, d)) & (v <= chi2.ppf(0.975, d))
    return ChiSquareCheck(float(v.mean()), total / n,
                          (float(chi2.ppf(alpha / 2, total) / n), float(chi2.ppf(1 - alpha / 2, total) / n)),
                          float(inside.mean()), n)


def autocorrelation_time(x: np.ndarray, window: float = 5.0) -> float:
    """Integrated autocorrelation time ``τ = 1 + 2 Σ_k ρ_k`` of a series, in samples (Sokal's automatic window:
    the sum runs to the first lag ``M ≥ window · τ(M)``). ``N / τ`` is the series' effective number of
    independent samples. A constant series gives 1."""
    x = np.asarray(x, dtype=float).reshape(-1)
    n = x.size
    if n < 2 or not np.isfinite(x).all():
        raise ValueError(f"autocorrelation_time: need at least 2 finite values, got {n} (finite: "
                         f"{int(np.isfinite(x).sum())})")
    y = x - x.mean()
    var = float(y @ y) / n
    if var == 0.0:
        return 1.0
    f = np.fft.rfft(y, 2 * n)
    rho = np.fft.irfft(f * np.conj(f))[:n] / (n * var)
    tau = 2.0 * np.cumsum(rho) - 1.0
    m = np.arange(n)
    stop = np.flatnonzero(m >= window * tau)
    return float(max(tau[stop[0]] if stop.size else tau[-1], 1.0))


def nees_stats(err: np.ndarray, covs: np.ndarray) -> dict:
    """Position NEES ``eᵀ Σ⁻¹ e`` per frame (2 dof) against the two-sided 95 % chi-square bounds, and the 95 %
    band of its time average for one run of correlated frames.

    The band (``mean_bounds_95``): the errors of one run are correlated from frame to frame, so its ``N``
    frames hold ``N_eff = N / τ`` independent ones (``τ``: :func:`autocorrelation_time` of the NEES series).
    A consistent estimator's average then lies in ``χ²_{2.5 %, 97.5 %}(2 N_eff) / N_eff`` (the sum of ``N``
    correlated χ²(2) terms has variance ``4 N τ``). The time-average interval of independent terms
    (:func:`chi_square_check`) would be far too narrow here; this one is wider where the run's errors persist.
    """
    from scipy.stats import chi2

    values = nees(err, covs)
    lo, hi = chi2.ppf(0.025, 2), chi2.ppf(0.975, 2)
    tau = autocorrelation_time(values) if values.size > 1 else 1.0
    n_eff = values.size / tau
    band = [float(chi2.ppf(0.025, 2 * n_eff) / n_eff), float(chi2.ppf(0.975, 2 * n_eff) / n_eff)]
    mean = float(values.mean())
    return {"mean": mean, "median": float(np.median(values)), "expected_mean": 2.0,
            "expected_median": float(chi2.ppf(0.5, 2)),
            "bounds_95": [float(lo), float(hi)],
            "fraction_inside_95": float(np.mean((values >= lo) & (values <= hi))),
            "fraction_above_upper": float(np.mean(values > hi)),
            "autocorrelation_frames": tau, "effective_frames": n_eff, "mean_bounds_95": band,
            "mean_inside": bool(band[0] <= mean <= band[1])}


@dataclass(frozen=True)
class Innovation:
    """One measurement's innovation at one estimator update.

    Attributes:
        step: index of the graph step (0 for the first frame).
        estimator: the updated estimator.
        interconnection: the factor.
        sensors: the sensors among its inputs (empty: a tie to other estimators only).
        innovation: ``(m,)`` ``ν = -h(x⁻, v)``.
        S: ``(m, m)`` ``H P⁻ Hᵀ + R``.
        nis: ``νᵀ S⁻¹ ν``.
        rejected: the innovation gate rejected the reading (the estimate did not take it). It
            counts in the NIS all the same: a consistent filter's NIS is χ² over every reading,
            and leaving out the gated tail (0.1 % of them at the default 0.999 gate) would bias
            the mean NIS low by about 0.7 % (χ²(2): 2 → 1.986).
    """

    step: int
    estimator: str
    interconnection: str
    sensors: tuple[str, ...]
    innovation: np.ndarray
    S: np.ndarray
    nis: float
    rejected: bool = False

    @property
    def dim(self) -> int:
        return self.innovation.size


def predicted_belief(spec, prior: Belief, controls: Sequence[torch.Tensor]) -> Belief:
    """``(x⁻, P⁻) = (f(x, u), F P Fᵀ + Q)``: the torch twin's prediction step (no evidence)."""
    from wtfg.surrogate import twin_update

    with torch.no_grad():
        return twin_update(spec, prior, [c.detach() for c in controls], ()).detach()


class UpdateRecorder:
    """Collects the predicted belief and the innovations of estimator updates while a graph steps.

    A context manager: inside it, every :meth:`wtfg.GtsamEstimator.update` of the chosen
    estimators also records its prediction ``(x⁻, P⁻)`` and one :class:`Innovation` per bound
    factor, and every step the readings its innovation gate rejected (``rejected=True``); on exit
    the graph and its estimators are as before. An update that fails records nothing.

    Args:
        graph: the running graph.
        estimators: the estimators to record (default: all).

    Attributes:
        innovations: every recorded innovation, in update order.
        predictions: ``{(step, estimator): predicted belief}``.

    Example:
        >>> from wtfg import Action, Graph, RecursiveEstimator, Sensor
        >>> from wtfg.factors import DirectMeasurement, Velocity
        >>> world = Graph().add(
        ...     Action("v", 2), Sensor("z", 2, 0.01),
        ...     RecursiveEstimator("x", 2, ([0, 0], [1, 1]), Velocity("v", 0.1)),
        ...     DirectMeasurement("fix", "x", "z", 2),
        ... ).build()
        >>> with UpdateRecorder(world) as rec:
        ...     _ = world.step({"z": [0.2, 0.1]}, {"v": [1.0, 0.0]}, gradients=False)
        >>> i = rec.innovations[0]
        >>> i.interconnection, i.innovation.round(3).tolist(), round(i.nis, 4)
        ('fix', [0.1, 0.1], 0.0198)
    """

    def __init__(self, graph: AiconGraph, estimators: Iterable[str] | None = None):
        names = list(graph.estimators) if estimators is None else list(estimators)
        unknown = [n for n in names if n not in graph.estimators]
        if unknown:
            raise ValueError(f"UpdateRecorder: no estimator named {unknown} in this graph; "
                             f"it has {list(graph.estimators)}")
        self.graph, self.names = graph, names
        self.innovations: list[Innovation] = []
        self.predictions: dict[tuple[int, str], Belief] = {}

    def __enter__(self) -> UpdateRecorder:
        for n in self.names:
            est = self.graph.estimators[n]
            est.update = self._tap(n, est, est.update)  # instance attribute, shadows the method
        self.graph.step = self._tap_step(self.graph.step)
        return self

    def __exit__(self, *exc_info) -> None:
        for n in self.names:
            self.graph.estimators[n].__dict__.pop("update", None)
        self.graph.__dict__.pop("step", None)

    def _tap_step(self, step):
        def recorded(*args, **kw):
            result = step(*args, **kw)
            sensors = self.graph.sensors
            for g in self.graph.rejected_innovations:
                if g.estimator in self.names:
                    ic = self.graph.structure.interconnections[g.interconnection]
                    self.innovations.append(Innovation(self.graph.step_count - 1, g.estimator, g.interconnection,
                                                       tuple(i for i in ic.inputs if i in sensors),
                                                       g.innovation, 0.5 * (g.S + g.S.T), g.nis, rejected=True))
            return result

        return recorded

    def _tap(self, name, est, update):
        def recorded(controls, factors, *, predicted=None):
            prior = est.belief
            belief = update(controls, factors, predicted=predicted)
            self._record(name, est.spec, prior, controls, factors)
            return belief

        return recorded

    def _record(self, name, spec, prior, controls, factors) -> None:
        step = self.graph.step_count
        pred = predicted_belief(spec, prior, controls)
        self.predictions[(step, name)] = pred
        P = pred.cov.numpy()
        sensors = self.graph.sensors
        for f in factors:
            if f.linearized is not None:
                r, J = (t[0].numpy() for t in f.linearized)
            else:
                values = list(f.values)
                values[f.slot] = pred.mean.unsqueeze(0)
                with torch.no_grad():
                    res, jac = f.interconnection.linearize(*values)
                r, J = res[0].numpy(), jac[f.slot][0].numpy()
            S = J @ P @ J.T + f.noise.detach().numpy()
            S = 0.5 * (S + S.T)
            ic = f.interconnection
            self.innovations.append(Innovation(step, name, ic.name, tuple(i for i in ic.inputs if i in sensors),
                                               -r, S, nis(-r, S)))


@dataclass(frozen=True)
class Setting:
    """One perturbation of the recorded measurements.

    Attributes:
        noise_scale: the perturbed sensors' noise std becomes this times the recorded one (>= 1:
            extra Gaussian noise is added; recorded noise cannot be removed).
        dropout: probability that a perturbed sensor's reading is dropped (each reading, each step).
        assumed_scale: the graph is told this times its sensors' noise std (``None``: the same as
            ``noise_scale``, a correctly specified graph).
    """

    noise_scale: float = 1.0
    dropout: float = 0.0
    assumed_scale: float | None = None

    def __post_init__(self):
        if not self.noise_scale >= 1.0:
            raise ValueError(f"Setting: noise_scale must be >= 1 (the recorded readings already carry the "
                             f"sensor noise; extra noise can only be added), got {self.noise_scale}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"Setting: dropout is a probability in [0, 1), got {self.dropout}")
        if self.assumed_scale is not None and not self.assumed_scale > 0:
            raise ValueError(f"Setting: assumed_scale must be > 0, got {self.assumed_scale}")

    @property
    def assumed(self) -> float:
        """The factor on the graph's sensor noise std."""
        return self.noise_scale if self.assumed_scale is None else self.assumed_scale


def settings_grid(noise_scales: Iterable[float] = (1.0,), dropouts: Iterable[float] = (0.0,),
                  assumed_scales: Iterable[float | None] = (None,)) -> list[Setting]:
    """Every combination of the given noise scales, dropouts and assumed scales (``None``: matched),
    each once (an assumed scale equal to the noise scale is the matched setting)."""
    out, seen = [], set()
    for a in assumed_scales:
        for s in noise_scales:
            for d in dropouts:
                setting = Setting(s, d, a)
                key = (setting.noise_scale, setting.dropout, setting.assumed)
                if key not in seen:
                    seen.add(key)
                    out.append(setting)
    return out


def scaled_sensor_noise(graph: Graph, scales: Mapping[str, float]) -> Graph:
    """A copy of the builder ``graph`` whose sensors ``scales`` have their noise std multiplied.

    The other components are shared (they are immutable) and keep their order, so the update
    order is unchanged.
    """
    from wtfg.components import Action, Goal, RecursiveEstimator, Sensor
    from wtfg.interconnection import Interconnection

    sensors = graph.of_kind(Sensor)
    unknown = [s for s in scales if s not in sensors]
    if unknown:
        raise ValueError(f"scaled_sensor_noise: {unknown} are not sensors of the graph; "
                         f"its sensors are {list(sensors)}")
    out = Graph()
    for kind in (Sensor, RecursiveEstimator, Interconnection, Action, Goal):
        for n, c in graph.of_kind(kind).items():
            if kind is Sensor and n in scales:
                c = Sensor(n, c.dim, c.cov * float(scales[n]) ** 2)
            out.add(c)
    return out


def estimation_subgraph(graph: Graph, estimators: Iterable[str]) -> Graph:
    """The part of the builder ``graph`` that the ``estimators`` depend on, without goals.

    Keeps the estimators, every estimator they read (transitively, through the interconnections
    that update them), those interconnections and the sensors and actions they use. The kept
    estimators update exactly as in the whole graph; the others (e.g. a map nobody reads) are not
    run. Raises ``ValueError`` if the update order of the kept estimators would change.
    """
    from wtfg.components import Action, RecursiveEstimator, Sensor
    from wtfg.interconnection import Interconnection
    from wtfg.wiring import Wiring

    full = Wiring.resolve(graph)
    wanted = list(estimators)
    unknown = [n for n in wanted if n not in full.estimators]
    if unknown:
        raise ValueError(f"estimation_subgraph: no estimator named {unknown}; the graph has {list(full.estimators)}")
    keep, todo = set(), list(wanted)
    while todo:
        n = todo.pop()
        if n in keep:
            continue
        keep.add(n)
        todo += [k for ic, _ in full.feeds[n] for k in ic.inputs if k in full.estimators]
    ics = {ic.name for n in keep for ic, _ in full.feeds[n]}
    used = {i for n in ics for i in full.interconnections[n].inputs}
    used |= {a for n in keep for a in full.estimators[n].process.controls}
    out = Graph()
    for kind, names in ((Sensor, used), (RecursiveEstimator, keep), (Interconnection, ics), (Action, used)):
        for n, c in graph.of_kind(kind).items():
            if n in names:
                out.add(c)
    order = Wiring.resolve(out).order
    if order != tuple(n for n in full.order if n in keep):
        raise ValueError(f"estimation_subgraph: the estimators {wanted} would update in another order "
                         f"({order}) than in the whole graph; evaluate them on the whole graph")
    return out


IdealFn = Callable[[Frame], Mapping[str, np.ndarray]]
"""``frame -> {sensor: noiseless reading}`` for the sensors whose true reading the frame's ground truth gives."""


def perturb_frames(frames: Sequence[Frame], noise: Mapping[str, float], setting: Setting, *,
                   seed: int | Sequence[int] = 0, ideal: IdealFn | None = None) -> list[Frame]:
    """The frames with the sensors in ``noise`` made noisier and thinned as ``setting`` says.

    A reading of sensor ``s`` (recorded noise std ``noise[s]``) gets ``N(0, (k² - 1) σ_s² I)``
    added, ``k`` the noise scale, and is dropped with probability ``setting.dropout``. The random
    numbers depend on ``seed`` only, not on the setting (common random numbers: a higher dropout
    drops a superset of the readings, a higher scale scales the same draws).

    ``ideal``: fresh noise instead — a reading whose noiseless value ``ideal(frame)`` gives becomes
    that value plus ``N(0, k² σ_s² I)``, so every seed is an independent Monte-Carlo replicate of the
    recorded trajectory (the estimators do not act on the world, so the trajectory stays valid).
    """
    rng = np.random.default_rng(seed)
    extra = float(np.sqrt(setting.noise_scale**2 - 1.0))
    out = []
    for f in frames:
        z = dict(f.measurements)
        true = ideal(f) if ideal is not None else {}
        for s in sorted(noise):
            if s not in z:
                continue
            v = np.asarray(z[s], dtype=float)
            xi, u = rng.standard_normal(v.shape), rng.random()
            if u < setting.dropout:
                del z[s]
            elif s in true:
                z[s] = np.asarray(true[s], dtype=float).reshape(v.shape) + setting.noise_scale * float(noise[s]) * xi
            else:
                z[s] = v + extra * float(noise[s]) * xi
        out.append(Frame(f.step, f.time, z, f.actions, f.ground_truth))
    return out


@dataclass
class RunTrace:
    """Per-step errors, covariances and innovations of some estimators over one run.

    Attributes:
        steps: ``{estimator: (T_e,)}`` the steps (frame indices) with a truth for it.
        errors: ``{estimator: (T_e, n)}`` estimate minus truth at those steps.
        covs: ``{estimator: (T_e, n, n)}`` the covariances there.
        nees: ``{estimator: (T_e,)}``.
        innovations: every innovation of those estimators (:class:`Innovation`).
    """

    steps: dict[str, np.ndarray] = field(default_factory=dict)
    errors: dict[str, np.ndarray] = field(default_factory=dict)
    covs: dict[str, np.ndarray] = field(default_factory=dict)
    nees: dict[str, np.ndarray] = field(default_factory=dict)
    innovations: list[Innovation] = field(default_factory=list)


def evaluate_run(world: AiconGraph, frames: Sequence[Frame], truth: TruthFn,
                 estimators: Sequence[str] | None = None) -> RunTrace:
    """Reset ``world``, step it on ``frames`` (estimation only) and collect errors and innovations.

    Args:
        world: the built graph.
        frames: the run (each frame's measurements and the actions that led to it; readings of
            sensors and actions the graph does not have, e.g. those of a part left out by
            :func:`estimation_subgraph`, are ignored).
        truth: the true state of (some of) the estimators at a frame.
        estimators: the estimators to evaluate (default: those of ``world`` that ``truth`` gives at
            the first frame).
    """
    if not frames:
        raise ValueError("evaluate_run: the run has no frames")
    names = [n for n in truth(frames[0]) if n in world.estimators] if estimators is None else list(estimators)
    errs: dict[str, list] = {n: [] for n in names}
    covs: dict[str, list] = {n: [] for n in names}
    steps: dict[str, list] = {n: [] for n in names}
    world.reset()
    with UpdateRecorder(world, names) as rec:
        for k, f in enumerate(frames):
            z = {n: v for n, v in f.measurements.items() if n in world.sensors}
            u = {n: v for n, v in f.actions.items() if n in world.actions}
            result = world.step(z, u, gradients=False)
            t = truth(f)
            for n in names:
                if n in t:
                    b = result.beliefs[n]
                    errs[n].append(b.mean.numpy() - np.asarray(t[n], dtype=float).reshape(-1))
                    covs[n].append(b.cov.numpy())
                    steps[n].append(k)
    trace = RunTrace(innovations=rec.innovations)
    for n in names:
        dim = world.estimators[n].spec.dim
        trace.steps[n] = np.asarray(steps[n], dtype=int)
        trace.errors[n] = np.asarray(errs[n], dtype=float).reshape(-1, dim)
        trace.covs[n] = np.asarray(covs[n], dtype=float).reshape(-1, dim, dim)
        trace.nees[n] = nees(trace.errors[n], trace.covs[n]) if len(errs[n]) else np.zeros(0)
    return trace


def _names(estimators: str | Sequence[str]) -> list[str]:
    return [estimators] if isinstance(estimators, str) else list(estimators)


def run_averaged_nees(traces: Sequence[RunTrace], estimators: str | Sequence[str]
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """The Monte-Carlo NEES check: at each step, the NEES averaged over the runs that reach it.

    With ``R_t`` independent runs at step ``t``, ``R_t ε̄_t ~ χ²(R_t d)`` for a consistent estimator.
    Several estimators (of one dimension ``d``) pool as further samples at each step.

    Returns:
        ``ε̄_t`` ``(T,)``, ``R_t`` ``(T,)`` and the fraction of steps with ``ε̄_t`` inside its two-sided
        95 % bounds ``χ²_{0.025, 0.975}(R_t d) / R_t`` (NaN without steps).
    """
    from scipy.stats import chi2

    by_step: dict[int, list[float]] = {}
    dims = set()
    for n in _names(estimators):
        for t in traces:
            dims.add(t.errors[n].shape[1])
            for k, v in zip(t.steps[n], t.nees[n]):
                by_step.setdefault(int(k), []).append(float(v))
    if len(dims) > 1:
        raise ValueError(f"run_averaged_nees: the estimators {estimators} differ in dimension ({sorted(dims)}); "
                         "pool only estimators of one dimension")
    if not by_step:
        return np.zeros(0), np.zeros(0, dtype=int), float("nan")
    keys = sorted(by_step)
    mean = np.array([np.mean(by_step[k]) for k in keys])
    runs = np.array([len(by_step[k]) for k in keys])
    d = dims.pop()
    lo, hi = chi2.ppf(0.025, runs * d) / runs, chi2.ppf(0.975, runs * d) / runs
    return mean, runs, float(np.mean((mean >= lo) & (mean <= hi)))


def summarise(traces: Sequence[RunTrace], estimators: str | Sequence[str], *, alpha: float = 0.05,
              sensors_only: bool = True) -> dict:
    """Accuracy and consistency of one estimator (or several of one dimension, pooled), over runs.

    Returns ``rmse`` (``sqrt`` of the mean squared error norm; the steps before the first
    measurement, on the prior, weigh in it), ``median_error`` (of the error norm), the NEES and NIS checks
    (:func:`chi_square_check`) flattened into ``nees_*`` / ``nis_*`` keys, the Monte-Carlo NEES
    check ``nees_runs_fraction_95`` (:func:`run_averaged_nees`), ``steps`` and ``measurements``.
    ``sensors_only``: count only innovations of factors with a sensor input (a tie to other
    estimators is not a measurement and its innovations are not independent).
    """
    names = _names(estimators)
    err = np.concatenate([t.errors[n] for n in names for t in traces])
    ne = np.concatenate([t.nees[n] for n in names for t in traces])
    inn = [i for t in traces for i in t.innovations if i.estimator in names and (i.sensors or not sensors_only)]
    norm = np.sqrt(np.sum(err**2, axis=1))
    row = {"rmse": float(np.sqrt(np.mean(norm**2))) if len(err) else float("nan"),
           "median_error": float(np.median(norm)) if len(err) else float("nan"),
           "steps": int(len(ne)), "measurements": len(inn)}
    for key, check in (("nees", chi_square_check(ne, err.shape[1], alpha=alpha)),
                       ("nis", chi_square_check([i.nis for i in inn], [i.dim for i in inn], alpha=alpha))):
        row.update({f"{key}_mean": check.mean, f"{key}_expected": check.expected, f"{key}_low": check.bounds[0],
                    f"{key}_high": check.bounds[1], f"{key}_inside": check.inside,
                    f"{key}_fraction_95": check.fraction_inside_95})
    row["nees_runs_fraction_95"] = run_averaged_nees(traces, names)[2]
    row.update(run_level_nees(traces, names, alpha=alpha))
    return row


def run_level_nees(traces: Sequence[RunTrace], estimators: str | Sequence[str], *, alpha: float = 0.05) -> dict:
    """The mean NEES judged with runs as the independent units (``nees_mc_*``).

    Successive errors of one run are correlated (a slowly converging estimate stays off for many
    steps), so the interval of :func:`chi_square_check`, which takes every step as independent, is
    too narrow for a time average. Independent runs (Monte-Carlo replicates) are independent: with
    ``m_r`` the mean NEES of run ``r`` (over its steps and the ``estimators``), the mean of the
    ``m_r`` is judged against ``d ± z_{1-α/2} s / √R`` (``s`` their standard deviation), which
    contains ``d`` with probability about ``1 - α`` for a consistent estimator. Needs two runs with steps
    (otherwise the values are ``None``).

    Returns ``nees_mc_mean``, ``nees_mc_low``, ``nees_mc_high``, ``nees_mc_inside`` and ``nees_mc_runs``.
    """
    from scipy.stats import norm

    names = _names(estimators)
    means, dims = [], set()
    for t in traces:
        values = np.concatenate([t.nees[n] for n in names])
        dims |= {t.errors[n].shape[1] for n in names if len(t.errors[n])}
        if values.size:
            means.append(float(values.mean()))
    if len(means) < 2 or len(dims) != 1:  # None, not NaN: the rows go to JSON
        return {"nees_mc_mean": None, "nees_mc_low": None, "nees_mc_high": None, "nees_mc_inside": False,
                "nees_mc_runs": len(means)}
    d, m = float(dims.pop()), np.asarray(means)
    half = float(norm.ppf(1 - alpha / 2) * m.std(ddof=1) / np.sqrt(m.size))
    return {"nees_mc_mean": float(m.mean()), "nees_mc_low": d - half, "nees_mc_high": d + half,
            "nees_mc_inside": bool(d - half <= m.mean() <= d + half), "nees_mc_runs": int(m.size)}


def consistency_table(graph: Graph, runs: Sequence[Sequence[Frame]], truth: TruthFn, noise: Mapping[str, float],
                      settings: Sequence[Setting], *, estimators: Sequence[str] | None = None,
                      groups: Mapping[str, Sequence[str]] | None = None, seed: int = 0, alpha: float = 0.05,
                      ideal: IdealFn | None = None, replicates: int = 1, progress: bool = False) -> list[dict]:
    """Re-run the estimators of ``graph`` on recorded ``runs`` under each setting; one row per
    (setting, estimator) or (setting, group).

    Args:
        graph: the graph builder the runs were recorded with (its sensor noise is the assumed one).
        runs: the recorded frames of each run (e.g. ``list(ReplayDriver(log).frames())``).
        truth: the true states at a frame (see :data:`TruthFn`).
        noise: ``{sensor: std of its recorded noise}``: the sensors whose noise is scaled and
            which are dropped (others are fed as recorded).
        settings: the perturbations (see :class:`Setting`, :func:`settings_grid`).
        estimators: which estimators to tabulate (default: those ``truth`` gives); only they and
            the estimators they read are run (:func:`estimation_subgraph`).
        groups: ``{label: estimators}`` to pool estimators of one dimension into one row each
            (default: one row per estimator, labelled by its name).
        seed: run ``k`` is perturbed with the seed ``(seed, k)`` under every setting (replicate ``j``:
            ``(seed, k, j)``).
        alpha: the acceptance intervals cover ``1 - alpha``.
        ideal: the noiseless readings of the ``noise`` sensors at a frame: each replicate then draws
            fresh sensor noise (:func:`perturb_frames`), a Monte-Carlo run of the recorded trajectory.
        replicates: Monte-Carlo replicates of every recorded run (more than one needs ``ideal``).

    Returns:
        rows with ``estimator`` (the estimator or the group label), ``noise_scale``,
        ``assumed_scale``, ``dropout``, ``runs`` and the keys of :func:`summarise`.
    """
    if not runs:
        raise ValueError("consistency_table: no runs given; record some first")
    if not settings:
        raise ValueError("consistency_table: no settings given (e.g. settings_grid((1, 2), (0, 0.5)))")
    if isinstance(replicates, bool) or not isinstance(replicates, int) or replicates < 1:
        raise ValueError(f"consistency_table: replicates must be a positive integer, got {replicates!r}")
    if replicates > 1 and ideal is None:
        raise ValueError("consistency_table: replicates > 1 needs ideal (the noiseless readings), or every replicate "
                         "would be the recorded run again; give the task's ideal readings")
    from wtfg.threads import one_thread

    one_thread()  # tiny matrices: BLAS threads only contend (consistent search estimators: 107 ms a step, 32 with one)
    names = list(truth(runs[0][0])) if estimators is None else list(estimators)
    if groups is None:
        groups = {n: [n] for n in names}
    names = list(dict.fromkeys([*names, *(n for g in groups.values() for n in g)]))
    rows = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(settings) * len(runs) * replicates, unit="run", desc="consistency")
    worlds: dict[float, AiconGraph] = {}
    for s in settings:
        if s.assumed not in worlds:
            scaled = scaled_sensor_noise(graph, {n: s.assumed for n in noise})
            worlds[s.assumed] = estimation_subgraph(scaled, names).build()
        traces = []
        for k, frames in enumerate(runs):
            for j in range(replicates):
                key = (seed, k) if replicates == 1 else (seed, k, j)
                perturbed = perturb_frames(frames, noise, s, seed=key, ideal=ideal)
                traces.append(evaluate_run(worlds[s.assumed], perturbed, truth, names))
                if bar is not None:
                    bar.update(1)
        for label, members in groups.items():
            rows.append({"estimator": label, "noise_scale": s.noise_scale, "assumed_scale": s.assumed,
                         "dropout": s.dropout, "runs": len(runs), "replicates": replicates,
                         "fresh_noise": ideal is not None, **summarise(traces, members, alpha=alpha)})
    if bar is not None:
        bar.close()
    return rows


def plot_sweep(rows: Sequence[Mapping], path=None):
    """RMSE, median error, mean NEES and mean NIS against the noise scale, one column per estimator
    (or group) of ``rows`` (from :func:`consistency_table`), with the 95 % interval of the average.

    Solid lines: the graph told the scaled noise (matched); dashed: the graph assumes a fixed noise
    (``assumed_scale`` differs from ``noise_scale``, labelled by it). The grey band is the interval
    of the average at dropout 0, matched. Returns the figure (saved to ``path`` when given).
    """
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("plot_sweep: no rows to plot")
    labels = list(dict.fromkeys(r["estimator"] for r in rows))
    fig, axes = plt.subplots(4, len(labels), figsize=(3.2 * len(labels), 11), squeeze=False)
    metrics = (("rmse", "RMSE [m]"), ("median_error", "median error [m]"), ("nees_mean", "mean NEES"),
               ("nis_mean", "mean NIS"))
    for j, label in enumerate(labels):
        mine = [r for r in rows if r["estimator"] == label]
        curves: dict[tuple, list] = {}
        for r in mine:
            a = r["assumed_scale"]
            if a == r["noise_scale"]:
                curves.setdefault(("matched", r["dropout"]), []).append(r)
        for r in mine:
            a = r["assumed_scale"]
            if a != r["noise_scale"]:  # starts from the matched point where the two agree
                start = [m for m in mine
                         if m["noise_scale"] == a == m["assumed_scale"] and m["dropout"] == r["dropout"]]
                curves.setdefault((f"assumed ×{a:g}", r["dropout"]), start).append(r)
        for (mode, drop), pts in curves.items():
            pts = sorted(pts, key=lambda r: r["noise_scale"])
            style = dict(ls="-" if mode == "matched" else "--", marker="o", label=f"{mode}, dropout {drop:g}")
            for i, (key, _) in enumerate(metrics):
                axes[i, j].plot([r["noise_scale"] for r in pts], [r[key] for r in pts], **style)
        band = sorted((r for r in mine if r["assumed_scale"] == r["noise_scale"] and r["dropout"] == 0.0),
                      key=lambda r: r["noise_scale"])
        for i, stat in ((2, "nees"), (3, "nis")):
            if band:
                x = [r["noise_scale"] for r in band]
                axes[i, j].fill_between(x, [r[f"{stat}_low"] for r in band], [r[f"{stat}_high"] for r in band],
                                        color="0.85", label="95 % interval (matched, dropout 0)")
                axes[i, j].plot(x, [r[f"{stat}_expected"] for r in band], "k:", lw=1)
        for i in range(4):
            axes[i, j].set_yscale("log")
        axes[0, j].set_title(label)
        axes[-1, j].set_xlabel("noise scale k")
    for i, (_, name) in enumerate(metrics):
        axes[i, 0].set_ylabel(name)
    axes[0, 0].legend(fontsize=6)
    axes[2, 0].legend(fontsize=6)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
