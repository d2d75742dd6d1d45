"""Direct measurement: a sensor measures an estimated quantity (or a slice of it)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from wtfg.interconnection import Interconnection


class DirectMeasurement(Interconnection):
    """``h(x, z) = x[idx] - z``: the sensor ``measurement`` reads the estimator ``state``.

    Args:
        name: interconnection name.
        state: estimator name (dim ``n``).
        measurement: sensor name (dim ``m``).
        indices: which state components the sensor sees (default: all, ``m = n``).
        dim: ``m``, the measured dimension (implied by ``indices`` when given).
    """

    def __init__(self, name: str, state: str, measurement: str, dim: int | None = None, *,
                 indices: Sequence[int] | None = None, **kw):
        self.indices = None if indices is None else tuple(indices)
        m = len(self.indices) if self.indices is not None else dim
        if m is None:
            raise ValueError(f"DirectMeasurement '{name}': give dim (the measured dimension) or indices=")
        super().__init__(name, (state, measurement), m, **kw)

    def residual(self, x, z):
        sel = x if self.indices is None else x[:, list(self.indices)]
        return sel - z

    def jacobians(self, x, z):
        B, n = x.shape
        m = self.dim
        if self.indices is None:
            Jx = torch.eye(n, dtype=x.dtype)
        else:
            Jx = torch.zeros(m, n, dtype=x.dtype)
            Jx[torch.arange(m), list(self.indices)] = 1.0
        Jz = -torch.eye(m, dtype=x.dtype)
        return Jx.expand(B, m, n), Jz.expand(B, m, m)

    def gtsam_factor(self, key, slot, values, noise):
        """On the state, ``x - z`` is GTSAM's ``PriorFactorVector`` (full-state measurements only)."""
        if slot != 0 or self.indices is not None:
            return None
        import gtsam

        return gtsam.PriorFactorVector(key, values[1][0].detach().numpy(), noise)
