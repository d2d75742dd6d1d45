"""The curvature of the negative log-likelihood at the MAP, in four structures.

The Laplace posterior precision is ``H = s·C + diag(α)``: ``C = ∇²_θ L`` the curvature of the
misfit (see :mod:`wtfg.evidence.likelihoods`), ``s = 1/σ²`` (Gaussian) or 1, ``α`` the prior
precision of each parameter. Structures of ``C``:

* ``exact`` — the full Hessian ``∇²_θ L`` by ``torch.func`` (reverse over reverse: small ``d``);
* ``ggn`` — the generalised Gauss–Newton ``Σ_n J_nᵀ Λ_n J_n`` (``J_n = ∂f_n/∂θ``), equal to the
  exact Hessian when the outputs are affine in ``θ``;
* ``kron`` — Kronecker-factored GGN (K-FAC): per ``linear`` block ``(out, in+1)`` with inputs
  ``a_n`` and output-gradient factors ``b_n = ∂f_n/∂s_nᵀ R_n``, ``C_block ≈ (1/n) (Σ b bᵀ) ⊗ (Σ a aᵀ)``
  (``n`` the rows behind ``A``: a layer shared across positions counts each, K-FAC "expand");
  ``dense`` blocks keep their joint GGN (its diagonal above :data:`DENSE_GGN_MAX` parameters), from
  exact per-row gradients where the forward pass recorded a layer norm's affine part, else by
  Jacobians; blocks do not couple;
* ``diag`` — the diagonal of the GGN.

Every structure gives ``log|H|`` in closed form from eigenvalues (a Kronecker product's are the
products of its factors'), differentiable in ``s`` and ``α``, which is what the evidence-optimal
hyperparameters need.
"""

from __future__ import annotations

import math
import warnings
from abc import ABC, abstractmethod

import torch
from torch.func import jacrev
from wtfg.evidence.likelihoods import misfit, output_hessian_root

STRUCTURES = ("exact", "ggn", "kron", "diag")
DENSE_GGN_MAX = 2000
"""``kron`` keeps the joint GGN of the ``dense`` blocks up to this many parameters, their diagonal above."""


class LaplaceError(RuntimeError):
    """The Laplace approximation cannot be formed (a non-positive-definite posterior precision, a NaN)."""


def _check_logdet(values: torch.Tensor, structure: str) -> None:
    if not bool((values > 0).all()):
        raise LaplaceError(f"the posterior precision ({structure} structure) is not positive definite at the MAP "
                           f"(smallest eigenvalue {float(values.min()):.3g}): the fit has not reached a mode or the "
                           "mode is a saddle; raise max_iter, or use the ggn/kron/diag structures, which are "
                           "positive semidefinite by construction")


class Curvature(ABC):
    """``C`` at the MAP; :meth:`logdet` gives ``log|s·C + diag(α)|``."""

    structure: str
    dim: int

    @abstractmethod
    def logdet(self, scale: torch.Tensor, alpha: torch.Tensor, group_index: torch.Tensor) -> torch.Tensor:
        """``log|s·C + diag(α[group_index])|``; ``alpha`` is ``(G,)`` per prior group, ``group_index`` ``(d,)``."""

    @abstractmethod
    def trace_inverse(self, scale: torch.Tensor, alpha: torch.Tensor, group_index: torch.Tensor) -> torch.Tensor:
        """``(G,)``: per prior group, the trace of ``(s·C + diag(α))⁻¹`` over the group's parameters."""

    @abstractmethod
    def dense(self) -> torch.Tensor:
        """``C`` as a ``(d, d)`` matrix (for tests and small models)."""


class DenseCurvature(Curvature):
    """A full ``(d, d)`` matrix (the ``exact`` and ``ggn`` structures)."""

    def __init__(self, matrix: torch.Tensor, structure: str):
        self.matrix = 0.5 * (matrix + matrix.T)
        self.structure = structure
        self.dim = matrix.shape[0]
        self._eig = torch.linalg.eigvalsh(self.matrix) if self.dim else self.matrix.new_zeros(0)

    def logdet(self, scale, alpha, group_index):
        if self.dim == 0:
            return scale.new_zeros(())
        if len(alpha) == 1:
            values = scale * self._eig + alpha[0]
            _check_logdet(values.detach(), self.structure)
            return torch.log(values).sum()
        h = scale * self.matrix + torch.diag(alpha[group_index])
        _check_logdet(torch.linalg.eigvalsh(h.detach()), self.structure)
        return torch.linalg.slogdet(h)[1]

    def trace_inverse(self, scale, alpha, group_index):
        if len(alpha) == 1:
            values = scale * self._eig + alpha[0]
            _check_logdet(values, self.structure)
            return (1.0 / values).sum().reshape(1)
        h = scale * self.matrix + torch.diag(alpha[group_index])
        _check_logdet(torch.linalg.eigvalsh(h), self.structure)
        diag = torch.linalg.inv(h).diagonal()
        return torch.zeros(len(alpha), dtype=diag.dtype).index_add(0, group_index, diag)

    def dense(self):
        return self.matrix


class DiagonalCurvature(Curvature):
    """The diagonal ``(d,)`` of ``C``."""

    structure = "diag"

    def __init__(self, diagonal: torch.Tensor):
        self.diagonal = diagonal
        self.dim = diagonal.shape[0]

    def logdet(self, scale, alpha, group_index):
        values = scale * self.diagonal + alpha[group_index]
        _check_logdet(values.detach(), self.structure)
        return torch.log(values).sum()

    def trace_inverse(self, scale, alpha, group_index):
        values = scale * self.diagonal + alpha[group_index]
        _check_logdet(values, self.structure)
        return torch.zeros(len(alpha), dtype=values.dtype).index_add(0, group_index, 1.0 / values)

    def dense(self):
        return torch.diag(self.diagonal)


class KroneckerCurvature(Curvature):
    """Block-diagonal ``C``: ``(1/n) G ⊗ A`` per linear block, full matrices or diagonals for the dense blocks.

    ``kron`` is a list of ``(index (out·(in+1),), G (out, out), A (in+1, in+1), n)`` (``n`` the rows
    behind ``A``); ``dense`` a list of ``(index, matrix)``; ``diagonal`` a list of ``(index, (k,) diagonal)``.
    """

    structure = "kron"

    def __init__(self, dim: int, kron: list, dense: list, diagonal: list = ()):
        self.dim = dim
        self.kron = kron
        self.dense_blocks = list(dense)
        self.diagonal_blocks = list(diagonal)
        self._kron_eig = [(torch.linalg.eigvalsh(g) / n, torch.linalg.eigvalsh(a)) for _, g, a, n in kron]
        # (index, curvature of those parameters) for the dense and the diagonal blocks alike
        self._rest = ([(index, DenseCurvature(m, "kron")) for index, m in self.dense_blocks]
                      + [(index, DiagonalCurvature(d)) for index, d in self.diagonal_blocks])

    def _block_values(self, scale, alpha, group_index):
        for (index, *_), (eg, ea) in zip(self.kron, self._kron_eig):
            groups = group_index[index].unique()
            if len(groups) != 1:
                raise LaplaceError("a Kronecker block spans two prior groups; give each linear block one group")
            values = scale * torch.outer(eg, ea).reshape(-1) + alpha[groups[0]]
            _check_logdet(values.detach(), self.structure)
            yield int(groups[0]), values

    def logdet(self, scale, alpha, group_index):
        total = scale.new_zeros(()) if isinstance(scale, torch.Tensor) else torch.zeros((), dtype=torch.float64)
        for _, values in self._block_values(scale, alpha, group_index):
            total = total + torch.log(values).sum()
        for index, block in self._rest:
            local_groups, local_index = group_index[index].unique(return_inverse=True)
            total = total + block.logdet(scale, alpha[local_groups], local_index)
        return total

    def trace_inverse(self, scale, alpha, group_index):
        out = torch.zeros(len(alpha), dtype=torch.float64)
        for g, values in self._block_values(scale, alpha, group_index):
            out[g] += (1.0 / values).sum()
        for index, block in self._rest:
            local_groups, local_index = group_index[index].unique(return_inverse=True)
            out = out.index_add(0, local_groups, block.trace_inverse(scale, alpha[local_groups], local_index))
        return out

    def dense(self):
        c = torch.zeros(self.dim, self.dim, dtype=torch.float64)
        for index, g, a, n in self.kron:
            c[index.unsqueeze(1), index.unsqueeze(0)] = torch.kron(g, a) / n
        for index, m in self.dense_blocks:
            c[index.unsqueeze(1), index.unsqueeze(0)] = m
        for index, d in self.diagonal_blocks:
            c[index, index] = d
        return c


JACOBIAN_BUDGET = 4_000_000
"""Numbers one chunk of rows may hold in its Jacobians ``(rows, K, d)``."""
BACKWARD_BUDGET = 20_000_000
"""Numbers one chunk's batched backward may hold: ``jacrev`` pulls back the ``rows·K`` output directions at
once, each through the whole chunk's activations, so its memory grows with ``rows² · K · (activations per row)``."""


def _chunks(n: int, k: int, d: int, per_row: int = 0):
    """Row ranges whose Jacobians ``(rows, K, d)`` stay within :data:`JACOBIAN_BUDGET` numbers and whose batched
    backward (``rows·K`` directions through ``rows · per_row`` saved activations) within :data:`BACKWARD_BUDGET`."""
    step = max(1, JACOBIAN_BUDGET // max(1, k * d))
    if per_row:
        step = min(step, max(1, math.isqrt(BACKWARD_BUDGET // max(1, k * per_row))))
    for start in range(0, n, step):
        yield slice(start, min(n, start + step))


def _activations_per_row(policy, data, theta) -> int:
    """The numbers the forward pass saves for its backward, per row (measured on a few rows)."""
    part = data.head(min(len(data), 4))
    saved = [0]

    def pack(t):
        saved[0] += t.numel()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        policy.predict(theta.detach().clone().requires_grad_(True), part)
    return -(-saved[0] // len(part))


def _ggn_pieces(policy, data, theta, index=None):
    """Yield ``R_nᵀ J_n`` ``(rows, K, d')`` chunk by chunk (``J`` w.r.t. ``theta[index]`` if given)."""
    k = policy.predict(theta.detach(), data.head(1)).shape[1]
    sub_dim = theta.numel() if index is None else len(index)
    per_row = _activations_per_row(policy, data, theta)
    for rows in _chunks(len(data), k, sub_dim, per_row):
        part = data.subset(rows)
        with warnings.catch_warnings():  # attention's fused backward has no batching rule: torch loops, and says so
            warnings.filterwarnings("ignore", message="There is a performance drop")
            if index is None:
                jac = jacrev(lambda t, part=part: policy.predict(t, part))(theta)
            else:
                def f(sub, part=part):
                    return policy.predict(theta.index_put((index,), sub), part)
                jac = jacrev(f)(theta[index])
        root = output_hessian_root(policy.likelihood, policy.predict(theta.detach(), part))
        yield torch.einsum("nkj,nkd->njd", root, jac)


def _ggn_matrix(policy, data, theta, index=None) -> torch.Tensor:
    d = theta.numel() if index is None else len(index)
    c = torch.zeros(d, d, dtype=torch.float64)
    for m in _ggn_pieces(policy, data, theta, index):
        flat = m.reshape(-1, d)
        c += flat.T @ flat
    return c


def _kron(policy, data, theta, layout) -> KroneckerCurvature:
    """K-FAC for the linear blocks; for the dense ones their GGN (joint up to :data:`DENSE_GGN_MAX` parameters,
    else its diagonal): from exact per-row gradients where the forward pass recorded a layer norm's affine
    part (:class:`wtfg.evidence.networks.NormAffine`), by Jacobians for the rest."""
    linear = [b for b in layout.blocks if b.kind == "linear"]
    theta_g = theta.detach().clone().requires_grad_(True)
    record: list = []
    f = policy.outputs(layout.unflatten(theta_g), data, record)
    calls: dict[str, list] = {}
    norms = [r for r in record if not isinstance(r, tuple)]
    for name, a, s in (r for r in record if isinstance(r, tuple)):  # a layer applied more than once: once per call
        calls.setdefault(name, []).append((a, s))
    missing = [b.name for b in linear if b.name not in calls]
    if missing:
        raise LaplaceError(f"{policy.name}: linear blocks {missing} were not recorded by its forward pass; "
                           "pass record to every MLP call")
    n, k = f.shape
    bad = [r for r in norms if r.s.shape[0] != n]
    if bad:
        raise LaplaceError(f"{policy.name}: a recorded layer norm's leading dimension is {bad[0].s.shape[0]}, not the "
                           f"{n} rows: per-row gradients need the rows first")
    root = output_hessian_root(policy.likelihood, f)
    names = [b.name for b in linear]
    outputs = [s for name in names for _, s in calls[name]] + [r.s for r in norms]
    owners = [name for name in names for _ in calls[name]]
    g_factors = {name: torch.zeros(calls[name][0][1].shape[1], calls[name][0][1].shape[1], dtype=torch.float64)
                 for name in names}
    per_row = {name: torch.zeros(k, n, layout.slices[name].stop - layout.slices[name].start, dtype=torch.float64)
               for r in norms for name in (r.weight, r.bias) if name is not None}
    for j in range(k if outputs else 0):
        grads = torch.autograd.grad(f, outputs, grad_outputs=root[:, :, j], retain_graph=True, allow_unused=True)
        for name, g in zip(owners, grads):
            if g is not None:
                g_factors[name] += g.T @ g
        for r, g in zip(norms, grads[len(owners):]):
            if g is None:
                continue
            rows = g.reshape(n, -1, g.shape[-1])
            if r.weight is not None:
                per_row[r.weight][j] += (rows * r.xhat.detach().reshape(rows.shape)).sum(1)
            if r.bias is not None:
                per_row[r.bias][j] += rows.sum(1)
    kron = []
    for b in linear:
        a = torch.cat([a.detach() for a, _ in calls[b.name]])
        # rows: one per (decision, position) the layer saw — K-FAC "expand" for shared weights
        kron.append((torch.arange(layout.slices[b.name].start, layout.slices[b.name].stop), g_factors[b.name],
                     a.T @ a, a.shape[0]))
    dense, diagonal = [], []

    def add(index, pieces):
        if len(index) <= DENSE_GGN_MAX:
            c = torch.zeros(len(index), len(index), dtype=torch.float64)
            for m in pieces:
                flat = m.reshape(-1, len(index))
                c += flat.T @ flat
            dense.append((index, c))
        else:  # too many for one matrix: their diagonal
            diag = torch.zeros(len(index), dtype=torch.float64)
            for m in pieces:
                diag += (m.reshape(-1, len(index)) ** 2).sum(0)
            diagonal.append((index, diag))

    def indices(blocks):
        return torch.cat([torch.arange(layout.slices[b].start, layout.slices[b].stop) for b in blocks])

    if per_row:
        add(indices(per_row), [torch.cat(list(per_row.values()), dim=2)])
    rest = [b.name for b in layout.blocks if b.kind == "dense" and b.name not in per_row]
    if rest:
        index = indices(rest)
        add(index, _ggn_pieces(policy, data, theta.detach(), index))
    return KroneckerCurvature(layout.dim, kron, dense, diagonal)


def curvature(policy, data, theta: torch.Tensor, structure: str) -> Curvature:
    """``C`` of ``policy`` on ``data`` at ``theta`` ``(d,)`` in the given structure (one of :data:`STRUCTURES`)."""
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
    theta = theta.detach()
    layout = policy.layout(data)
    if structure == "exact":
        c = jacrev(jacrev(lambda t: misfit(policy.likelihood, policy.predict(t, data), data)))(theta)
        result: Curvature = DenseCurvature(c, "exact")
    elif structure == "ggn":
        result = DenseCurvature(_ggn_matrix(policy, data, theta), "ggn")
    elif structure == "diag":
        diag = torch.zeros(layout.dim, dtype=torch.float64)
        for m in _ggn_pieces(policy, data, theta):
            diag += (m**2).sum(dim=(0, 1))
        result = DiagonalCurvature(diag)
    else:
        result = _kron(policy, data, theta, layout)
    if isinstance(result, DenseCurvature):
        pieces = [result.matrix]
    elif isinstance(result, DiagonalCurvature):
        pieces = [result.diagonal]
    else:
        pieces = ([m for _, g, a, _ in result.kron for m in (g, a)] + [m for _, m in result.dense_blocks]
                  + [d for _, d in result.diagonal_blocks])
    if not all(bool(torch.isfinite(p).all()) for p in pieces):
        raise LaplaceError(f"{policy.name}: the {structure} curvature has NaN or inf entries; check the dataset's "
                           "scale and the MAP fit")
    return result
