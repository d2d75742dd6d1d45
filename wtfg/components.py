"""The components of an AICON graph: sensors, recursive estimators, actions and goals.

Interconnections, the edges, live in :mod:`wtfg.interconnection`. Every component is a small
immutable description; the :class:`wtfg.Graph` builder wires them and the built
:class:`wtfg.AiconGraph` owns the running state (one GTSAM smoother per estimator).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from wtfg.belief import DTYPE, Belief, as_tensor
from wtfg.interconnection import _covariance, autograd_jacobians


def _check_dim(kind: str, name, dim) -> int:
    """``dim`` as a positive int, or an error that names the component."""
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
        raise ValueError(f"{kind} '{name}': dim must be a positive integer (the number of components), got {dim!r}")
    return dim


@dataclass(frozen=True)
class Sensor:
    """A named measurement with its noise, fed each step by a driver (or missing).

    Args:
        name: unique name in the graph.
        dim: measurement dimension.
        noise: ``(dim, dim)`` covariance, ``(dim,)`` variances or a scalar variance; positive
            definite.
        exact: a known input rather than a reading (e.g. the mask of which grid cells were
            seen): no noise and no outlier gate.
    """

    name: str
    dim: int
    noise: object = 1.0
    exact: bool = False
    cov: torch.Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        _check_dim("sensor", self.name, self.dim)
        if self.exact:
            object.__setattr__(self, "cov", torch.zeros(self.dim, self.dim, dtype=DTYPE))
            return
        cov = _covariance(self.noise, self.dim, f"sensor '{self.name}' noise")
        if torch.linalg.eigvalsh(cov).min() <= 0:
            raise ValueError(f"sensor '{self.name}': noise must be positive definite, got {self.noise!r}; give the "
                             "reading's variance (e.g. noise=1e-6), or exact=True for a known input such as a mask")
        object.__setattr__(self, "cov", cov)


@dataclass(frozen=True)
class Action:
    """An actuation signal: its dimension and box bounds.

    Args:
        name: unique name in the graph.
        dim: number of action components.
        low, high: bounds (scalars or ``(dim,)``); ``None`` for unbounded.
    """

    name: str
    dim: int
    low: object = None
    high: object = None

    def __post_init__(self):
        _check_dim("action", self.name, self.dim)
        for which in ("low", "high"):
            bound = getattr(self, which)
            if bound is not None:
                t = as_tensor(bound, name=f"action '{self.name}' {which}").expand(self.dim).clone()
                if bool(torch.isnan(t).any()):
                    raise ValueError(f"action '{self.name}': {which} bound {bound} is NaN; give a number or None "
                                     "(unbounded)")
                object.__setattr__(self, f"_{which}", t)
        if self.low is not None and self.high is not None and bool((self._low > self._high).any()):
            raise ValueError(f"action '{self.name}': low {self.low} exceeds high {self.high}")

    def clip(self, value: torch.Tensor) -> torch.Tensor:
        """Clip ``value`` ``(dim,)`` to the bounds."""
        if self.low is None and self.high is None:
            return value
        return torch.clamp(value, min=getattr(self, "_low", None), max=getattr(self, "_high", None))

    def zero(self) -> torch.Tensor:
        return torch.zeros(self.dim, dtype=DTYPE)


@dataclass(frozen=True)
class Goal:
    """A task cost over beliefs, whose gradients drive the actions.

    Args:
        name: unique name in the graph.
        inputs: names of the estimators the cost reads.
        cost: ``(*beliefs) -> scalar tensor``; differentiable in the beliefs' means (and
            covariances, where the cost uses them).
        available: optional ``(*beliefs) -> bool``; an unavailable goal exposes no paths this step.
    """

    name: str
    inputs: tuple[str, ...]
    cost: Callable[..., torch.Tensor]
    available: Callable[..., bool] | None = None

    def __post_init__(self):
        inputs = (self.inputs,) if isinstance(self.inputs, str) else tuple(self.inputs)
        if not inputs:
            raise ValueError(f"goal '{self.name}' reads no estimator: give inputs=('estimator', ...)")
        if not callable(self.cost):
            raise ValueError(f"goal '{self.name}': cost must be a function of the input beliefs, got {self.cost!r}")
        object.__setattr__(self, "inputs", inputs)


class ProcessModel(abc.ABC):
    """A recursive estimator's motion model ``x_t = f(x_{t-1}, u_1, ..., u_c)``.

    Args:
        controls: names of the actions that drive it, in the order :meth:`predict` takes them.
    """

    def __init__(self, controls: Sequence[str] = ()):
        self.controls = tuple(controls)

    @abc.abstractmethod
    def predict(self, x: torch.Tensor, *controls: torch.Tensor) -> torch.Tensor:
        """Args: ``x`` ``(B, n)``, each control ``(B, c_k)``. Returns ``(B, n)``."""

    def jacobians(self, x: torch.Tensor, *controls: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(B, n, n)`` w.r.t. ``x`` then ``(B, n, c_k)`` per control (autograd by default)."""
        return autograd_jacobians(self.predict, (x, *controls), x.shape[1])

    def noise(self, x: torch.Tensor, *controls: torch.Tensor) -> torch.Tensor | None:
        """``(n, n)`` process noise of this step as a function of the state ``(1, n)`` and controls.

        ``None`` (the default): the estimator's constant ``process_noise``. Override where the
        noise follows the motion, e.g. odometry whose error grows with the distance driven, so
        that a step without motion (an asynchronous measurement between odometry readings)
        adds no spurious uncertainty. Must be positive definite; may be differentiable in the
        controls (the torch twin uses it).
        """
        return None

    def gtsam_factor(self, prev_key: int, key: int, controls: Sequence[torch.Tensor], noise):
        """A native GTSAM factor for ``x_key - f(x_prev, u)``, or ``None`` (a custom factor is used).

        Optional speed-up for models GTSAM has built in; must equal the custom factor.
        """
        return None


class Static(ProcessModel):
    """The quantity does not move on its own: ``f(x) = x``."""

    def predict(self, x, *controls):
        return x

    def jacobians(self, x, *controls):
        B, n = x.shape
        return (torch.eye(n, dtype=x.dtype).expand(B, n, n),)

    def gtsam_factor(self, prev_key, key, controls, noise):
        import gtsam
        import numpy as np

        return gtsam.BetweenFactorVector(prev_key, key, np.zeros(noise.dim()), noise)


@dataclass(frozen=True)
class RecursiveEstimator:
    """A recursive estimator (RE) of one world quantity.

    Each RE becomes one GTSAM incremental fixed-lag smoother (:class:`wtfg.GtsamEstimator`)
    holding its own chain of states, a process factor per step and one custom factor per
    incident interconnection whose inputs are available.

    Args:
        name: unique name in the graph.
        dim: state dimension ``n``.
        prior: initial belief (a :class:`Belief`, or ``(mean, cov)``).
        process: the motion model (default :class:`Static`).
        process_noise: ``(n, n)`` covariance per step (or variances, or a scalar variance).
        lag: a fixed-lag smoother over this many steps (default 5): iSAM2 relinearises an
            earlier state whose estimate moved by more than 0.1 and re-solves the window, as an
            iterated filter would (needed where one linearisation is poor, e.g. a range–bearing
            sighting of a target with a broad prior). The gradient paths are the exact derivative
            of the estimate in every step without such a relinearisation; in a step with one
            (``StepResult.relinearized``) they differentiate the filter step, not the re-solve
            (measured in ``benchmarks/bench_gradients.py``). ``None``: a filter — each update
            starts GTSAM from the last marginal and takes one Gauss–Newton step at the predicted
            mean, exactly the update the torch twin differentiates (:mod:`wtfg.surrogate`).
        reanchor_every: a smoother restarts from the marginal of its latest state every this
            many steps, so memory and per-step work stay bounded on any run length (at least
            ``lag``; unused by a filter).
        cross_covariances: track this estimator's error cross-covariances with the other estimators
            that track theirs, and fold those of them it reads by the consider update instead of
            as independent (:mod:`wtfg.correlations`): consistent where estimates are read again
            and again. Off by default (AICON's fold, the paper's); GTSAM backend only.
    """

    name: str
    dim: int
    prior: object
    process: ProcessModel = field(default_factory=Static)
    process_noise: object = 1e-6
    lag: int | None = 5
    reanchor_every: int = 200
    cross_covariances: bool = False
    Q: torch.Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        _check_dim("estimator", self.name, self.dim)
        prior = self.prior if isinstance(self.prior, Belief) else Belief.of(*self.prior)
        if not bool(torch.isfinite(prior.mean).all()):
            raise ValueError(f"estimator '{self.name}': prior mean {prior.mean.tolist()} is not finite; start it "
                             "from a number (with a broad covariance where it is unknown)")
        if prior.dim != self.dim:
            raise ValueError(f"estimator '{self.name}': prior has dimension {prior.dim}, expected {self.dim}")
        _covariance(prior.cov, self.dim, f"estimator '{self.name}' prior covariance")
        if torch.linalg.eigvalsh(prior.cov).min() <= 0:
            raise ValueError(f"estimator '{self.name}': prior covariance must be positive definite")
        object.__setattr__(self, "prior", prior)
        Q = _covariance(self.process_noise, self.dim, f"estimator '{self.name}' process noise")
        if torch.linalg.eigvalsh(Q).min() <= 0:
            raise ValueError(
                f"estimator '{self.name}': process noise must be positive definite "
                "(use a small variance such as 1e-9 for a quantity that does not move)"
            )
        object.__setattr__(self, "Q", Q)
        if self.lag is not None and (self.lag < 1 or self.reanchor_every < self.lag):
            raise ValueError(f"estimator '{self.name}': a smoother needs lag >= 1 steps and reanchor_every >= lag "
                             f"(got lag={self.lag}, reanchor_every={self.reanchor_every}); lag=None makes it a filter")
