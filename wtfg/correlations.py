r"""Cross-covariances between estimators: the consider fold of re-used estimates.

AICON folds the uncertainty of the other inputs of an interconnection as if their errors were new
at every step (:func:`wtfg.interconnection.folded_noise`). When an estimator reads the same
estimate again and again — a target fixed from the drone's position at every sighting, a
robot-frame estimate tied to the world estimate at every step — those errors are the same, or
strongly correlated, from step to step, and the reader grows overconfident (data incest).

For the estimators flagged ``RecursiveEstimator(cross_covariances=True)`` the graph keeps the
first-order cross-covariances ``C_ij = Cov(e_i, e_j)`` of their errors ``e = x̂ - x`` (a
:class:`CrossCovariances` ledger) and folds a tracked input ``o`` of a factor updating ``n`` by
conditioning on ``n``'s own error (a Schmidt "consider" update): with ``A = C_on P_n⁻¹`` and
``Σ_o|n = P_o - C_on P_n⁻¹ C_no``,

.. math::

    e_o = A\,e_n + ε, \quad ε \sim N(0, Σ_{o|n}) \perp e_n
    \;\Rightarrow\; H' = H_n + H_o A, \quad R' = R + H_o Σ_{o|n} H_o^T,

a factor on ``x_n`` alone whose noise is independent of ``x_n``: GTSAM's posterior is then the
exact (first-order) Bayesian update, and the Schmidt–Kalman filter's. With no cross-covariance
recorded (``C_on = 0``) this is AICON's fold. After the update, with ``K_f = P_n⁺ H'_fᵀ R'_f⁻¹``
and the linearised residual ``r_f = H_f e_n + Σ_o H_{f,o} e_o + v_f``,

.. math::

    e_n^+ = e_n^- - \sum_f K_f r_f, \qquad
    C_{nj}^+ = C_{nj} - \sum_f K_f \big(H_f C_{nj} + \sum_o H_{f,o} C_{oj}\big)

for every other tracked ``j`` (``C_jj = P_j``); a prediction ``e_n ← F e_n + w`` maps ``C_nj ← F
C_nj``. Sensors' noise is taken as independent of every estimate, and untracked estimators as
independent of everything (AICON's assumption). The consider factors are linear at the
predicted mean (GTSAM does not relinearise them), which is what one Gauss–Newton step does.

Gradient paths: the torch twin differentiates the same update with ``A`` and ``Σ_o|n`` held fixed
(they are functions of covariances only), which is the exact derivative wherever the covariances do not
depend on the actions (linear-Gaussian graphs, such as the search graph's positions).

What it neglects: two factors of one update that read correlated estimates are folded as
independent of each other (exact when at most one factor of an update reads tracked estimates,
as in the task graphs), and one reading that feeds two estimators in a step is taken as two
independent readings. The paper's graphs fold as AICON does; this is an option
(``GraphConfig.cross_covariances`` on the search graph).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from wtfg.interconnection import Interconnection, folded_noise

JITTER = 1e-12
"""Relative floor on a consider factor's noise: ``R' += JITTER · (tr(R_aicon)/m) I``. A tie that the
estimator already holds (``H' ≈ 0``, ``R' ≈ 0``: nothing new) then enters as a vanishing update
instead of an ill-posed one."""


class CrossCovariances:
    """The joint error covariance of the tracked estimators (their covariances on the diagonal).

    Args:
        dims: ``{estimator: dimension}`` of the tracked estimators.
    """

    def __init__(self, dims: Mapping[str, int]):
        self.names = tuple(dims)
        self.slices: dict[str, slice] = {}
        start = 0
        for n, d in dims.items():
            self.slices[n] = slice(start, start + d)
            start += d
        self.joint = np.zeros((start, start))

    def __contains__(self, name: str) -> bool:
        return name in self.slices

    def reset(self, covs: Mapping[str, torch.Tensor]) -> None:
        """Independent errors with these covariances (the priors)."""
        self.joint[:] = 0.0
        for n, s in self.slices.items():
            self.joint[s, s] = covs[n].detach().numpy()

    def snapshot(self) -> np.ndarray:
        return self.joint.copy()

    def restore(self, joint: np.ndarray) -> None:
        self.joint[:] = joint

    def block(self, a: str, b: str) -> np.ndarray:
        return self.joint[self.slices[a], self.slices[b]]

    def predict(self, name: str, F: torch.Tensor, cov_pred: torch.Tensor) -> None:
        """``e_n ← F e_n + w``: ``C_nj ← F C_nj`` for the others, ``P_n ← P⁻``."""
        s, F = self.slices[name], F.detach().numpy()
        row = F @ self.joint[s, :]
        self.joint[s, :] = row
        self.joint[:, s] = row.T
        self.joint[s, s] = cov_pred.detach().numpy()

    def consider(self, name: str, ic: Interconnection, slot: int, values: Sequence[torch.Tensor],
                 jacobians: Sequence[torch.Tensor], H: torch.Tensor, R: torch.Tensor,
                 covs: Sequence[torch.Tensor | None]):
        """``(H', R', R_rest)`` of a factor updating ``name`` (input ``slot``), its tracked inputs conditioned on it.

        Args:
            ic, slot, values: the factor's interconnection, the updated input and the ``(1, n_k)`` input
                values (its linearisation point); ``jacobians`` ``(m, n_k)`` its Jacobian w.r.t. each.
            H, R: the factor's Jacobian w.r.t. ``name`` and its AICON-folded noise (differentiable).
            covs: the input covariances AICON folded.

        ``R_rest`` is the noise independent of every tracked estimate (the factor's own and its untracked
        inputs'). Returns ``None`` when the factor reads no other tracked estimator (AICON's fold is then exact).
        """
        others = [k for k, n in enumerate(ic.inputs) if k != slot and n in self.slices and covs[k] is not None]
        if not others:
            return None
        rest = [None if k in others else c for k, c in enumerate(covs)]
        R_rest = folded_noise(ic, slot, values, rest, [J.unsqueeze(0) for J in jacobians])
        s = self.slices[name]
        idx = np.concatenate([np.arange(self.slices[ic.inputs[k]].start, self.slices[ic.inputs[k]].stop)
                              for k in others])
        C_on = self.joint[idx, s]
        P = self.joint[s, s]
        A = np.linalg.solve(P, C_on.T).T  # C_on P⁻¹
        cond = self.joint[np.ix_(idx, idx)] - A @ C_on.T
        cond = 0.5 * (cond + cond.T)
        w, V = np.linalg.eigh(cond)
        cond = (V * np.clip(w, 0.0, None)) @ V.T  # rounding can leave it a hair indefinite
        H_o = torch.cat([jacobians[k] for k in others], dim=-1)
        H_new = H + H_o @ torch.from_numpy(A)
        R_new = R_rest + H_o @ torch.from_numpy(cond) @ H_o.mT
        m = R.shape[-1]
        floor = JITTER * float(torch.diagonal(R.detach()).sum()) / m
        R_new = 0.5 * (R_new + R_new.mT) + floor * torch.eye(m, dtype=R.dtype)
        return H_new, R_new, R_rest

    def update(self, name: str, posterior: torch.Tensor, factors: Sequence[tuple]) -> None:
        """After ``name``'s update: the joint covariance through the update's error map (Joseph form).

        With the gains ``K_f = P⁺ H'_fᵀ R'_f⁻¹`` the update used, ``e_n⁺ = e_n + G e - Σ_f K_f v_f``
        (``G = -Σ_f K_f [H_f, H_{f,o}]`` on the tracked errors ``e``), so ``Σ⁺ = T Σ Tᵀ + Σ_f K_f R_f Kᵀ_f``
        with ``T = I + E_n G``: valid for any gain, hence stable to rounding in ``P⁺``.

        Args:
            posterior: GTSAM's ``P⁺`` ``(n, n)``.
            factors: per used factor ``(ic, slot, jacobians, H', R', R_rest, H)``: its interconnection,
                the updated slot, the Jacobians w.r.t. every input, the Jacobian and noise the update
                used, the noise independent of the tracked estimates and the plain Jacobian w.r.t. ``name``.
        """
        s = self.slices[name]
        P_plus = posterior.detach().numpy()
        G = np.zeros((s.stop - s.start, self.joint.shape[0]))
        fresh = np.zeros((s.stop - s.start,) * 2)
        for ic, slot, jacobians, H_used, R_used, R_rest, H in factors:
            Hu, Ru = H_used.detach().numpy(), R_used.detach().numpy()
            K = P_plus @ np.linalg.solve(Ru, Hu).T  # P⁺ H'ᵀ R'⁻¹
            G[:, s] -= K @ H.detach().numpy()
            for k, n in enumerate(ic.inputs):
                if k != slot and n in self.slices:
                    G[:, self.slices[n]] -= K @ jacobians[k].detach().numpy()
            fresh += K @ R_rest.detach().numpy() @ K.T
        T = np.eye(self.joint.shape[0])
        T[s, :] += G
        joint = T @ self.joint @ T.T
        joint[s, s] += fresh
        self.joint[:] = 0.5 * (joint + joint.T)
