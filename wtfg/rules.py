"""Action rules: from the per-path gradients of a step to the next action.

* AICON's steepest path (paper eq. ``aicon_og``): ``a ← a - w ∇^{p*}``, ``p* = argmax_p ‖∇^p‖``.
* The admissible modulated law (eq. ``admissible``): ``a ← a - Ξ Σ_p κ_p ∇^p`` with
  ``κ = softmax(z_κ)`` on the simplex and ``Ξ = Exp(sym(z_Ξ))`` symmetric positive definite
  (eq. ``policy``). The corner ``κ = e_{p*}``, ``Ξ = I`` (times ``w``) is the steepest rule.
* The selector + gain form of appendix B: one path chosen by index, scaled by a gain ``κ_r``.
* Nullspace candidate directions of the steepest gradient (handover, appendix B.2).

Every rule returns the *descent step* ``Δ`` (what is subtracted); :func:`descend` applies it
either incrementally (``a^{t+1} = a^t - Δ``, the paper's form) or as an absolute command
(``a^{t+1} = -Δ``, a velocity proportional to the gradient).
"""

from __future__ import annotations

import torch

from wtfg.paths import ActionPaths


def steepest(paths: ActionPaths, goal: str | None = None) -> int | None:
    """Index of the available path (of ``goal``'s, if given) with the largest gradient norm (``None`` if none is)."""
    best, index = -1.0, None  # the first of equal norms wins, as argmax's
    for i, (norm, ok, p) in enumerate(zip(paths.gradients.norm(dim=1).tolist(), paths.available.tolist(),
                                          paths.paths)):
        if ok and (goal is None or p.goal == goal) and norm > best:
            best, index = norm, i
    return index


def steepest_step(paths: ActionPaths, gain: float = 1.0, goal: str | None = None) -> torch.Tensor:
    """``Δ = w ∇^{p*}`` over all paths or ``goal``'s (zero when none is available). Returns ``(d_a,)``."""
    i = steepest(paths, goal)
    if i is None:
        return torch.zeros(paths.gradients.shape[1], dtype=paths.gradients.dtype)
    return gain * paths.gradients[i]


def simplex(logits: torch.Tensor, available: torch.Tensor | None = None) -> torch.Tensor:
    """``κ = softmax(z)`` over ``(..., P)``, with unavailable paths given zero weight."""
    if available is not None:
        if not bool(available.any()):
            return torch.zeros_like(logits)
        logits = logits.masked_fill(~available, float("-inf"))
    return torch.softmax(logits, dim=-1)


def spd(z: torch.Tensor) -> torch.Tensor:
    """``Ξ = Exp((z + zᵀ)/2)``: symmetric positive definite for any square ``z`` ``(..., d, d)``."""
    return torch.linalg.matrix_exp(0.5 * (z + z.transpose(-1, -2)))


def modulated_step(gradients: torch.Tensor, kappa: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """``Δ = Ξ Σ_p κ_p ∇^p``.

    Args:
        gradients: ``(..., P, d)`` path gradients.
        kappa: ``(..., P)`` weights on the simplex (see :func:`simplex`).
        xi: ``(..., d, d)`` SPD preconditioner (see :func:`spd`).

    Returns:
        ``(..., d)`` the descent step.
    """
    combined = (kappa.unsqueeze(-1) * gradients).sum(-2)
    return (xi @ combined.unsqueeze(-1)).squeeze(-1)


def selector_step(paths: ActionPaths, index: int, gain: float) -> torch.Tensor:
    """Appendix B's selector + gain: ``Δ = κ_r ∇^{p_index}`` (zero if that path is unavailable)."""
    if not bool(paths.available[index]):
        return torch.zeros(paths.gradients.shape[1], dtype=paths.gradients.dtype)
    return gain * paths.gradients[index]


def nullspace_directions(gradient: torch.Tensor, tol: float = 1e-12) -> torch.Tensor:
    """Unit directions orthogonal to ``gradient`` ``(d,)``: ``±`` an orthonormal basis of ``∇⊥``.

    Returns ``(2(d-1), d)`` rows ``[u_1, -u_1, u_2, -u_2, ...]`` (four in 3-D). Moving along any
    of them leaves the steepest path's cost unchanged to first order; they are the nullspace
    candidates a selector may pick to get around an obstacle. For a zero gradient the basis of
    the whole space is returned (every direction is in the nullspace).
    """
    d = gradient.numel()
    g = gradient.reshape(d)
    norm = g.norm()
    if norm <= tol:
        basis = torch.eye(d, dtype=g.dtype)[: d - 1]
    else:
        # Orthonormal complement from the SVD of the 1 × d row: the last d-1 right-singular vectors.
        _, _, vh = torch.linalg.svd((g / norm).reshape(1, d))
        basis = vh[1:]
    return torch.stack([s * u for u in basis for s in (1.0, -1.0)])


def candidate_directions(paths: ActionPaths, n_real: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate descent directions of one arm: ``n_real`` path gradients + the nullspace of the steepest.

    Returns:
        ``(n_real + 2(d-1), d)`` unit directions and a ``(n_real + 2(d-1),)`` validity mask
        (missing or unavailable real paths are invalid; the nullspace set is valid when a
        steepest path exists). With ``d = 3`` and ``n_real = 3`` these are the handover's 7.
    """
    d = paths.gradients.shape[1]
    real = torch.zeros(n_real, d, dtype=paths.gradients.dtype)
    valid = torch.zeros(n_real + 2 * (d - 1), dtype=torch.bool)
    for i in range(min(n_real, len(paths))):
        n = paths.gradients[i].norm()
        if bool(paths.available[i]) and n > 0:
            real[i] = paths.gradients[i] / n
            valid[i] = True
    i = steepest(paths)
    if i is None:
        null = torch.zeros(2 * (d - 1), d, dtype=real.dtype)
    else:
        null = nullspace_directions(paths.gradients[i])
        valid[n_real:] = True
    return torch.cat([real, null]), valid


def descend(previous: torch.Tensor, step: torch.Tensor, *, incremental: bool = True) -> torch.Tensor:
    """``a^{t+1} = a^t - Δ`` (incremental, eq. ``aicon_og``) or ``a^{t+1} = -Δ`` (absolute)."""
    return previous - step if incremental else -step


class Steepest:
    """AICON's base rule for every action of a graph.

    Args:
        gain: ``w``, scalar or per action ``{name: w}``.
        incremental: apply eq. ``aicon_og`` literally (``a ← a - w∇``); ``False`` commands
            ``a = -w∇`` each step (a proportional velocity command).
    """

    def __init__(self, gain: float | dict[str, float] = 1.0, *, incremental: bool = False):
        self.gain = gain
        self.incremental = incremental

    def __call__(self, graph, result, previous: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {}
        for name, action in graph.actions.items():
            w = self.gain[name] if isinstance(self.gain, dict) else self.gain
            paths = result.paths.for_action(name)
            prev = previous.get(name, action.zero())
            out[name] = action.clip(descend(torch.as_tensor(prev, dtype=torch.float64), steepest_step(paths, w),
                                            incremental=self.incremental))
        return out
