"""Active interconnections: regularities ``h(x_1, ..., x_l) = 0`` between world quantities.

An :class:`Interconnection` is written once, as a pure batched torch function. The GTSAM adapter
(:mod:`wtfg.estimation`) wraps it in a ``gtsam.CustomFactor``; the torch twin
(:mod:`wtfg.surrogate`) calls it directly, so estimation and gradients use one definition.
"""

from __future__ import annotations

import abc
import weakref
from collections.abc import Callable, Sequence

import torch

from wtfg.belief import DTYPE, as_tensor


def autograd_jacobians(
    fn: Callable[..., torch.Tensor], values: Sequence[torch.Tensor], m: int
) -> tuple[torch.Tensor, ...]:
    """Jacobians of a batched function by one reverse-mode pass over replicated rows.

    Each input row is repeated ``m`` times and the ``i``-th copy is seeded with ``e_i``, so a
    single ``autograd.grad`` call gives every row of every Jacobian. The result stays
    differentiable w.r.t. inputs that require grad (the torch twin differentiates through it).

    Args:
        fn: maps inputs ``(B, n_k)`` to ``(B, m)``; rows must be independent.
        values: the inputs, each ``(B, n_k)``.
        m: output dimension.

    Returns:
        one ``(B, m, n_k)`` Jacobian per input.
    """
    B = values[0].shape[0]
    need_graph = any(v.requires_grad for v in values)
    with torch.enable_grad():
        reps = []
        for v in values:
            r = v.repeat_interleave(m, dim=0)
            reps.append(r if r.requires_grad else r.requires_grad_(True))
        out = fn(*reps)
        seed = torch.eye(m, dtype=out.dtype).repeat(B, 1)
        grads = torch.autograd.grad(out, reps, seed, create_graph=need_graph, allow_unused=True)
    return tuple(
        torch.zeros(B, m, v.shape[1], dtype=out.dtype) if g is None else g.reshape(B, m, v.shape[1])
        for g, v in zip(grads, values)
    )


GATE = 0.999
"""Default probability of an interconnection's innovation gate: a reading whose normalised innovation
lies beyond this quantile of ``χ²(m)`` is rejected."""


class Interconnection(abc.ABC):
    """An active interconnection (AI) between estimators, sensors and actions.

    Subclasses implement :meth:`residual` (and, on hot paths, :meth:`jacobians`).

    Args:
        name: unique name in the graph.
        inputs: names of the connected quantities, in the order :meth:`residual` takes them.
        dim: dimension ``m`` of the residual.
        noise: ``(m, m)`` covariance (or ``(m,)`` variances, or a scalar variance) of the
            regularity itself; the uncertainty of every other input is added to it to first
            order (``J_k Σ_k J_kᵀ``). ``None`` means exact (zero).
        updates: names of the estimators this AI feeds. ``None``: every estimator it reads.
            An AI that feeds only a new estimator leaves the existing ones untouched (the
            graph's structural compositionality).
        robust: Huber threshold (in standard deviations) for the GTSAM factor, or ``None``.
        gate: probability of the χ² innovation gate on the updates of this AI that read a sensor
            (a reading; see :meth:`wtfg.AiconGraph.step`), default :data:`GATE`; ``None``: no gate
            (robust losses stay available through ``robust``).
    """

    def __init__(
        self,
        name: str,
        inputs: Sequence[str],
        dim: int,
        *,
        noise=None,
        updates: Sequence[str] | None = None,
        robust: float | None = None,
        gate: float | None = GATE,
    ):
        if not inputs:
            raise ValueError(f"interconnection '{name}' connects no quantities: give it inputs")
        if len(set(inputs)) != len(inputs):
            raise ValueError(f"interconnection '{name}' lists an input twice: {list(inputs)}")
        if isinstance(dim, bool) or int(dim) != dim or int(dim) < 1:
            raise ValueError(f"interconnection '{name}': dim must be a positive integer (the residual's size), "
                             f"got {dim!r}")
        self.name = name
        self.inputs = tuple(inputs)
        self.dim = int(dim)
        self.updates = None if updates is None else tuple(updates)
        self.robust = robust
        if gate is not None and not (isinstance(gate, (int, float)) and 0.5 <= float(gate) < 1.0):
            raise ValueError(f"interconnection '{name}': gate is the χ² gate's probability, in [0.5, 1) (e.g. 0.999), "
                             f"or None for no gate; got {gate!r}")
        self.gate = None if gate is None else float(gate)
        self._noise = _covariance(noise, self.dim, f"interconnection '{name}' noise")

    @abc.abstractmethod
    def residual(self, *values: torch.Tensor) -> torch.Tensor:
        """The regularity. Args: one ``(B, n_k)`` tensor per input. Returns ``(B, m)``."""

    def jacobians(self, *values: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(B, m, n_k)`` Jacobian of the residual w.r.t. each input (autograd by default).

        Override with analytic Jacobians where the factor is hot; the factor tests check
        them against autograd, finite differences and GTSAM's linearisation.
        """
        return autograd_jacobians(self.residual, values, self.dim)

    def linearize(self, *values: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """``(residual, jacobians)`` at ``values``; override to share work between the two."""
        return self.residual(*values), self.jacobians(*values)

    def noise_cov(self, *values: torch.Tensor) -> torch.Tensor:
        """``(m, m)`` or ``(B, m, m)`` covariance of the regularity (constant by default)."""
        return self._noise

    def elementwise(self, slot: int) -> bool:
        """Whether residual component ``i`` depends on component ``i`` of the state at ``slot`` alone, and on at
        most one component of each other input's :meth:`input_support` (the same for every ``i``, in order):
        every Jacobian is then diagonal on its support, and an estimator with a diagonal covariance keeps it
        diagonal. The batched backend then updates such an estimator component by component
        (:class:`wtfg.batched.BatchedGraph`; the search map's bands). Default ``False``."""
        return False

    def input_support(self, k: int) -> slice | None:
        """The components of input ``k`` the residual depends on (``None``: all of them).

        Outside them the Jacobian columns are zero, so the noise fold (:func:`folded_noise`) reads only
        these: a factor on a block of a large sensor (the search map's bands of a 100-cell grid
        reading) folds its block, not the whole sensor. The factor tests check the zero columns.
        """
        return None

    def gtsam_factor(self, key: int, slot: int, values: Sequence[torch.Tensor], noise):
        """A native GTSAM factor equal to this one on the state at ``slot``, or ``None``.

        Optional speed-up for factors GTSAM has built in (no Python callback per
        linearisation). Must give the same error and Jacobian as :meth:`residual`; the factor
        tests check it. Args: the state's ``key``, its ``slot``, the ``(1, n_k)`` input values
        (others bound), the ``gtsam`` noise model.
        """
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, inputs={list(self.inputs)})"


class FunctionInterconnection(Interconnection):
    """An interconnection from a plain batched function (handy in notebooks and tests).

    Args:
        residual: ``(*values (B, n_k)) -> (B, m)``.
        jacobians: optional analytic Jacobians, same contract as :meth:`Interconnection.jacobians`.
    """

    def __init__(self, name, inputs, dim, residual: Callable[..., torch.Tensor], *, jacobians=None, **kw):
        super().__init__(name, inputs, dim, **kw)
        self._fn = residual
        self._jac = jacobians

    def residual(self, *values):
        return self._fn(*values)

    def jacobians(self, *values):
        return self._jac(*values) if self._jac is not None else super().jacobians(*values)


def folded_noise(
    ic: Interconnection,
    slot: int,
    values: Sequence[torch.Tensor],
    covs: Sequence[torch.Tensor | None],
    jacobians: Sequence[torch.Tensor] | None = None,
    *,
    batched: bool = False,
) -> torch.Tensor:
    """Noise of ``ic`` seen by the estimator at input ``slot``: ``R + Σ_{k≠slot} J_k Σ_k J_kᵀ``.

    This is the first-order fold of the other inputs' uncertainty (AICON's ``update_ekf``).

    Args:
        values: ``(1, n_k)`` input values (``values[slot]`` is the linearisation point); with
            ``batched``, ``(B, n_k)`` for ``B`` copies.
        covs: ``(n_k, n_k)`` covariance of each input, ``None`` for exact inputs (actions); with
            ``batched``, ``(n_k, n_k)`` (shared) or ``(B, n_k, n_k)``.
        jacobians: precomputed ``(1, m, n_k)`` (``(B, m, n_k)``) Jacobians at ``values``, if at hand.
        batched: fold every copy's own noise: the same sum on a leading batch dimension.

    Returns:
        ``(m, m)`` covariance, or ``(B, m, m)`` with ``batched``.
    """
    jac = ic.jacobians(*values) if jacobians is None else jacobians
    noise = ic.noise_cov(*values)
    if noise.ndim == 3 and not batched:
        noise = noise[0]
    total = noise
    for k, (J, C) in enumerate(zip(jac, covs)):
        if k == slot or C is None:
            continue
        Jk = J if batched else J[0]
        d = _diagonal(C)
        if d is not None and d.numel() and _is_zero(d):  # an exact input (a mask): nothing to fold
            continue
        cols = ic.input_support(k)
        if cols is not None:  # the Jacobian's other columns are zero
            Jk = Jk[..., cols]
            d, C = (d[cols], None) if d is not None else (None, C[..., cols, cols])
        total = total + ((Jk * d) @ Jk.mT if d is not None else Jk @ C @ Jk.mT)
    if batched and total.ndim == 2:  # no folded input: the constant noise, one per copy
        total = total.expand(values[slot].shape[0], *total.shape)
    return 0.5 * (total + total.mT)


def folded_variances(ic: Interconnection, slot: int, values: Sequence[torch.Tensor],
                     covs: Sequence[torch.Tensor | None], jacobians: Sequence[torch.Tensor]) -> torch.Tensor:
    """``(B, m)`` the diagonal of :func:`folded_noise` (batched) for a factor :meth:`~Interconnection.elementwise`
    in ``slot`` whose other inputs have diagonal covariances ``(n_k, n_k)`` (or ``None``): each fold term
    ``(J_k d_k) J_k`` on the Jacobians' diagonals, in the order the dense fold multiplies."""
    noise = ic.noise_cov(*values)
    total = torch.diagonal(noise, dim1=-2, dim2=-1).expand(values[slot].shape[0], ic.dim)
    for k, (J, C) in enumerate(zip(jacobians, covs)):
        if k == slot or C is None:
            continue
        d = _diagonal(C)
        if d is None:
            raise ValueError(f"folded_variances: input {k} of '{ic.name}' has a non-diagonal covariance")
        if d.numel() and _is_zero(d):
            continue
        cols = ic.input_support(k)
        if cols is not None:
            J, d = J[..., cols], d[cols]
        j = torch.diagonal(J, dim1=-2, dim2=-1)
        total = total + (j * d) * j
    return total


_DIAGONALS: dict[int, tuple] = {}  # id(C) → (weak reference to C, its diagonal or None)
_ZEROS: dict[int, tuple] = {}  # id(d) → (weak reference to d, whether it is all zero)


def _is_zero(d: torch.Tensor) -> bool:
    """Whether a cached diagonal (of :func:`_diagonal`) is all zero (an exact sensor's), decided once per tensor."""
    hit = _ZEROS.get(id(d))
    if hit is not None and hit[0]() is d:
        return hit[1]
    zero = not bool(d.any())
    key = id(d)
    _ZEROS[key] = (weakref.ref(d, lambda _, key=key: _ZEROS.pop(key, None)), zero)
    return zero


def _diagonal(C: torch.Tensor) -> torch.Tensor | None:
    """The diagonal of a constant ``(n, n)`` covariance that is diagonal (a sensor's noise, mostly), else ``None``.

    Decided once per tensor (a weak cache): ``J diag(d) Jᵀ`` is then ``(J * d) Jᵀ``, which for the 100-reading
    grid sensors of the search map is most of the fold's cost. A covariance with autograd history or a
    batch dimension is always folded in full.
    """
    if C.ndim != 2 or C.requires_grad:
        return None
    hit = _DIAGONALS.get(id(C))
    if hit is not None and hit[0]() is C:
        return hit[1]
    d = torch.diagonal(C)
    diag = d.clone() if torch.equal(torch.diag(d), C) else None
    key = id(C)
    _DIAGONALS[key] = (weakref.ref(C, lambda _, key=key: _DIAGONALS.pop(key, None)), diag)
    return diag


def _covariance(noise, dim: int, what: str) -> torch.Tensor:
    if noise is None:
        return torch.zeros(dim, dim, dtype=DTYPE)
    c = as_tensor(noise, name=what)
    if c.ndim == 0:
        c = c * torch.eye(dim, dtype=DTYPE)
    elif c.ndim == 1:
        c = torch.diag(c)
    if c.shape != (dim, dim):
        raise ValueError(f"{what}: shape {tuple(c.shape)} does not match dimension {dim}")
    if not torch.isfinite(c).all():
        raise ValueError(f"{what}: contains NaN or inf")
    if not torch.allclose(c, c.T):
        raise ValueError(f"{what}: covariance is not symmetric")
    if torch.linalg.eigvalsh(c).min() < -1e-12:
        raise ValueError(f"{what}: covariance is not positive semi-definite")
    return c
