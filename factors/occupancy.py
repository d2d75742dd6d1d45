"""Occupancy mapping from above: the grid cell of a position, masked grid observations, map entropy.

Three pieces a quadrotor's mapping graph needs (search and pressure plate):

* :class:`GridCell` — ``h = c - (p - low) / s``: the continuous cell coordinates ``c`` of a
  planar position ``p`` on a grid of cell side ``s`` (the "drone rel cell" estimate).
* :class:`MaskedGridObservation` — ``h = m ⊙ (o - z)``: a grid sensor reads the occupancy
  ``o`` of the cells it sees this step (mask ``m``, 0/1) as ``z``; unseen cells give a zero
  residual row and carry no information. One factor updates a whole band of cells at once.
* :func:`expected_map_entropy` — the "minimise map uncertainty" cost: the Bernoulli entropy
  ``H(p) = -p log p - (1 - p) log(1 - p)`` of each cell, weighted by how little of it a look
  from the cell coordinate ``c`` would leave, ``Σ_k H(o_k) (1 - w(|c - c_k|))`` with the
  heavy-tailed kernel ``w(r) = 1 / (1 + (r / ρ)²)``. Its gradient in ``c`` points to nearby
  unexplored cells and never vanishes while some remain.
"""

from __future__ import annotations

import torch

from wtfg.interconnection import Interconnection


class GridCell(Interconnection):
    """``h = c - (p - low) / s``: the cell coordinates ``c`` ``(B, 2)`` of a position ``p`` ``(B, ≥2)``.

    Jacobians: ``∂h/∂c = I``, ``∂h/∂p = -I / s`` (zero for components beyond ``(x, y)``).

    Args:
        name: interconnection name.
        cell: estimator of the cell coordinates.
        position: estimator of the position (its first two components are ``(x, y)``).
        low: the grid's lower corner (the same for ``x`` and ``y``).
        size: cell side ``s`` [m].
        updates: default ``(cell,)``.
        noise: as :class:`wtfg.interconnection.Interconnection` (default exact).

    Input order: ``(cell, position)``.
    """

    def __init__(self, name: str, cell: str, position: str, *, low: float, size: float, updates=None, **kw):
        if size <= 0:
            raise ValueError(f"'{name}': the cell size must be > 0, got {size}")
        super().__init__(name, (cell, position), 2, updates=(cell,) if updates is None else updates, **kw)
        self.low, self.size = float(low), float(size)

    def residual(self, c, p):
        return c - (p[:, :2] - self.low) / self.size

    def jacobians(self, c, p):
        B = c.shape[0]
        eye = torch.eye(2, dtype=c.dtype).expand(B, 2, 2)
        Jp = torch.zeros(B, 2, p.shape[1], dtype=c.dtype)
        Jp[:, :, :2] = -eye / self.size
        return eye, Jp


class MaskedGridObservation(Interconnection):
    """``h = m ⊙ (o - z)``: the cells a grid sensor sees, read into an occupancy estimate.

    The estimate ``o`` may hold a block of the grid: cells ``start … start + cells - 1`` of the
    sensors (a map split into bands keeps each estimator small; GTSAM's dense elimination of
    one ``G²``-dimensional state costs far more than that of a few bands).
    Jacobians (diagonal on the block): ``∂h/∂o = diag(m)``, ``∂h/∂m = diag(o - z)``,
    ``∂h/∂z = -diag(m)``. Make the mask sensor exact (``Sensor(..., exact=True)``: it is known which cells were seen)
    and the value sensor the reading noise; ``floor`` keeps the noise of unseen rows positive.

    Args:
        name: interconnection name.
        occupancy: estimator of the block's ``cells`` occupancies.
        seen: sensor of the 0/1 mask ``(B, N)`` over the whole grid.
        values: sensor of the readings ``(B, N)`` (anything where the mask is 0).
        cells: the block size.
        start: index of the block's first cell in the sensors.
        floor: variance added to every row.

    Input order: ``(occupancy, seen, values)``.
    """

    def __init__(self, name: str, occupancy: str, seen: str, values: str, cells: int, *, start: int = 0,
                 floor: float = 1e-6, updates=None, **kw):
        if cells < 1 or floor <= 0 or start < 0:
            raise ValueError(f"'{name}': need cells >= 1, start >= 0 and floor > 0, got {cells}, {start}, {floor}")
        super().__init__(name, (occupancy, seen, values), cells, noise=float(floor),
                         updates=(occupancy,) if updates is None else updates, **kw)
        self.start = int(start)

    def _block(self, t):
        if t.shape[1] < self.start + self.dim:
            raise ValueError(f"'{self.name}': a grid sensor of {t.shape[1]} cells has no cells "
                             f"{self.start}..{self.start + self.dim - 1}")
        return t[:, self.start:self.start + self.dim]

    def residual(self, o, m, z):
        return self._block(m) * (o - self._block(z))

    def elementwise(self, slot: int) -> bool:
        """In the occupancy: row ``i`` reads cell ``i`` of the block and cell ``start + i`` of the sensors."""
        return slot == 0

    def input_support(self, k: int) -> slice | None:
        """The block's cells of the two grid sensors (inputs 1 and 2); all of the occupancy."""
        return slice(self.start, self.start + self.dim) if k in (1, 2) else None

    def jacobians(self, o, m, z):
        mb, zb = self._block(m), self._block(z)
        B, N = m.shape
        Jm = torch.zeros(B, self.dim, N, dtype=o.dtype)
        Jz = torch.zeros(B, self.dim, N, dtype=o.dtype)
        Jm[:, :, self.start:self.start + self.dim] = torch.diag_embed(o - zb)
        Jz[:, :, self.start:self.start + self.dim] = torch.diag_embed(-mb)
        return torch.diag_embed(mb), Jm, Jz

    def gtsam_factor(self, key, slot, values, noise):
        """On the occupancy: GTSAM's ``PriorFactorVector`` on ``z`` with precisions ``m / σ²``.

        Unseen cells get precision zero, so the whitened error ``√(m/σ²) (o - z)`` equals the
        custom factor's ``m (o - z) / σ`` row by row (``σ²`` the folded variance of each row).
        """
        if slot != 0:
            return None
        import gtsam
        import numpy as np

        m, z = self._block(values[1])[0].detach().numpy(), self._block(values[2])[0].detach().numpy()
        var = np.diag(noise.covariance())
        return gtsam.PriorFactorVector(key, z, gtsam.noiseModel.Diagonal.Precisions(m / var))


def bernoulli_entropy(p: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """``-p log p - (1-p) log(1-p)`` elementwise, with ``p`` clamped to ``[eps, 1 - eps]`` [nats]."""
    q = p.clamp(eps, 1 - eps)
    return -(q * torch.log(q) + (1 - q) * torch.log1p(-q))


def cell_centres(size: int, dtype=torch.float64) -> torch.Tensor:
    """``(size², 2)`` centres ``(col + ½, row + ½)`` of a ``size × size`` grid, row-major."""
    c = torch.arange(size, dtype=dtype) + 0.5
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([xx.reshape(-1), yy.reshape(-1)], 1)


def expected_map_entropy(occupancy: torch.Tensor, cell: torch.Tensor, centres: torch.Tensor,
                         reach: float) -> torch.Tensor:
    """``Σ_k H(o_k) (1 - 1 / (1 + |c - c_k|² / ρ²))``.

    Args:
        occupancy: ``(n,)`` occupancy probabilities (estimate means).
        cell: ``(2,)`` cell coordinates of the sensor.
        centres: ``(n, 2)`` cell centres in the same coordinates.
        reach: ``ρ``, the kernel's half-weight radius in cells (the sensing radius).

    Returns:
        a scalar: the map entropy [nats] a look from ``cell`` would leave.
    """
    d2 = ((centres - cell) ** 2).sum(1)
    w = 1.0 / (1.0 + d2 / reach**2)
    return (bernoulli_entropy(occupancy) * (1.0 - w)).sum()
