"""Laplace-approximate evidence of a policy class: MAP fit, curvature, evidence-optimal hyperparameters.

:func:`fit_laplace` alternates (MacKay's evidence framework, in the coordinate-ascent form):

1. the MAP fit ``θ* = argmin s·L(θ) + ½ Σ_i α_i (θ_i - θ₀_i)²`` by L-BFGS (float64, full batch);
2. the curvature ``C`` at ``θ*`` (:mod:`wtfg.evidence.curvature`);
3. the hyperparameters — one prior precision ``α_g`` per prior group and, for Gaussian classes, the
   action noise ``σ`` (``s = 1/σ²``) — maximising the Laplace log evidence at fixed ``θ*`` and ``C``;

and reports the state of highest Laplace evidence among those it visited (the type-II maximum along
the way): a network's alternation, whose re-fits start at the previous mode, need not reach the
fixed point in ``hyper_steps``, and its last state is then not always its best.

When ``C`` does not depend on ``θ`` (outputs affine in ``θ``, Gaussian likelihood: Bayesian linear
regression), the Laplace evidence is exact and the alternation converges to the hyperparameters
that maximise the true marginal likelihood (the tests hold both against the closed form).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from wtfg.evidence.classes import PolicyClass
from wtfg.evidence.curvature import STRUCTURES, Curvature, DenseCurvature, LaplaceError, curvature
from wtfg.evidence.dataset import PolicyDataset
from wtfg.evidence.likelihoods import GAUSSIAN, check_targets, log_likelihood, misfit, n_targets
from wtfg.evidence.parameters import Layout
from wtfg.evidence.report import EvidenceReport

from wtfg.config import option


@dataclass
class LaplaceConfig:
    """How :func:`fit_laplace` fits and scores a class."""

    structure: str = option("auto", "Hessian structure: exact, ggn, kron, diag, or auto (ggn up to "
                                    "--dense-max-params parameters, kron above)")
    dense_max_params: int = option(2000, "auto uses the full GGN up to this many parameters")
    prior_precision: float = option(1.0, "prior precision α of every group (the start when optimised)")
    optimize_prior: bool = option(True, "optimise the prior precisions by evidence")
    noise: float = option(0.1, "Gaussian action noise σ (the start when optimised)")
    optimize_noise: bool = option(True, "optimise the action noise by evidence")
    max_iter: int = option(1000, "L-BFGS iterations of one MAP fit")
    refit_iter: int = option(0, "L-BFGS iterations of each re-fit after a hyperparameter update, which starts "
                                "at the previous mode (0: max_iter)")
    hyper_steps: int = option(30, "alternations of MAP fit and hyperparameter update")
    inner_steps: int = option(50, "fixed-point hyperparameter updates per alternation (at fixed MAP and curvature)")
    tolerance: float = option(1e-4, "stop when no log-hyperparameter changes by more than this")
    restarts: int = option(1, "MAP fits from different random starts (the best is kept)")
    seed: int = option(0, "seed of the random starts")

    def structure_for(self, d: int) -> str:
        """The structure used for a class with ``d`` parameters."""
        if self.structure == "auto":
            return "ggn" if d <= self.dense_max_params else "kron"
        if self.structure not in STRUCTURES:
            raise ValueError(f"structure must be 'auto' or one of {STRUCTURES}, got {self.structure!r}")
        return self.structure


@dataclass
class LaplaceFit:
    """A fitted Laplace approximation: the mode, its curvature, the hyperparameters and the :class:`EvidenceReport`."""

    policy: PolicyClass
    layout: Layout
    theta: torch.Tensor
    prior_mean: torch.Tensor
    curvature: Curvature
    report: EvidenceReport

    def posterior_precision(self) -> torch.Tensor:
        """``H = s·C + diag(α)`` ``(d, d)`` as a dense matrix."""
        r = self.report
        s = 1.0 / r.noise**2 if r.noise is not None else 1.0
        alpha = torch.tensor([r.prior_precision[g] for g in self.layout.groups], dtype=torch.float64)
        return s * self.curvature.dense() + torch.diag(alpha[self.layout.group_index()])


def log_evidence_terms(policy: PolicyClass, layout: Layout, data: PolicyDataset, misfit_value: torch.Tensor,
                       theta: torch.Tensor, prior_mean: torch.Tensor, log_alpha: torch.Tensor,
                       log_noise: torch.Tensor | None, curv: Curvature) -> dict[str, torch.Tensor]:
    """The Laplace evidence's terms (eq. ``occam_approx``), differentiable in ``log_alpha`` ``(G,)`` and ``log_noise``.

    Returns tensors ``log_likelihood``, ``log_prior_volume`` (and ``log_prior_volume/{group}``),
    ``log_posterior_volume``, ``log_occam``, ``log_evidence``; see :mod:`wtfg.evidence.report`.
    """
    gaussian = policy.likelihood == GAUSSIAN
    noise = torch.exp(log_noise) if gaussian else None
    scale = torch.exp(-2 * log_noise) if gaussian else torch.ones((), dtype=torch.float64)
    ell = log_likelihood(policy.likelihood, misfit_value, n_targets(policy.likelihood, data), noise)
    gidx = layout.group_index()
    alpha = torch.exp(log_alpha)
    out: dict[str, torch.Tensor] = {"log_likelihood": ell}
    log_v = torch.zeros((), dtype=torch.float64)
    dev2 = (theta - prior_mean) ** 2
    for g, name in enumerate(layout.groups):
        mask = gidx == g
        d_g = int(mask.sum())
        v_g = 0.5 * d_g * (math.log(2 * math.pi) - log_alpha[g]) + 0.5 * alpha[g] * dev2[mask].sum()
        out[f"log_prior_volume/{name}"] = v_g
        log_v = log_v + v_g
    out["log_prior_volume"] = log_v
    out["log_posterior_volume"] = 0.5 * layout.dim * math.log(2 * math.pi) - 0.5 * curv.logdet(scale, alpha, gidx)
    out["log_occam"] = out["log_posterior_volume"] - log_v
    out["log_evidence"] = ell + out["log_occam"]
    return out


def _map(policy, layout, data, theta0, prior_mean, alpha_vec, scale, max_iter,
         grad_tol=1e-7) -> tuple[torch.Tensor, float]:
    """L-BFGS on ``(s·L(θ) + ½ Σ α (θ-θ₀)²) / N``; returns ``θ*`` and the final gradient norm."""
    n = len(data)
    theta = theta0.detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=max_iter, tolerance_grad=grad_tol, tolerance_change=1e-12,
                            history_size=50, line_search_fn="strong_wolfe")

    def objective():
        fit = misfit(policy.likelihood, policy.outputs(layout.unflatten(theta), data), data)
        return (scale * fit + 0.5 * (alpha_vec * (theta - prior_mean) ** 2).sum()) / n

    def closure():
        opt.zero_grad()
        value = objective()
        if not bool(torch.isfinite(value)):
            raise LaplaceError(f"{policy.name}: the MAP objective became {float(value)}; lower the initial "
                               "prior precision or noise, or check the dataset's scale")
        value.backward()
        return value

    opt.step(closure)
    value = objective()
    (grad,) = torch.autograd.grad(value, theta)
    return theta.detach(), float(grad.norm())


def _newton_polish(policy, layout, data, theta, prior_mean, alpha_vec, scale, curv, structure):
    """One Newton step ``θ ← θ - H⁻¹ ∇J`` on the MAP objective (exact for a quadratic one), kept if ``J`` decreases.

    Returns ``(θ, C, improved)``.
    """
    def objective(t):
        fit = misfit(policy.likelihood, policy.outputs(layout.unflatten(t), data), data)
        return scale * fit + 0.5 * (alpha_vec * (t - prior_mean) ** 2).sum()

    t = theta.clone().requires_grad_(True)
    value = objective(t)
    (grad,) = torch.autograd.grad(value, t)
    h = scale * curv.dense() + torch.diag(alpha_vec)
    try:
        step = torch.linalg.solve(h, grad)
    except RuntimeError:
        return theta, curv, False
    candidate = theta - step
    with torch.no_grad():
        if not bool(objective(candidate) < value):
            return theta, curv, False
    return candidate, curvature(policy, data, candidate, structure), True


def _update_hyper(policy, layout, data, theta, prior_mean, log_alpha, log_noise, curv, config):
    """MacKay's fixed-point updates of ``log α`` and ``log σ`` at fixed ``θ*`` and ``C``.

    With ``γ_g = d_g - α_g tr_g(H⁻¹)`` the well-determined parameters of group ``g``:
    ``α_g ← γ_g / ‖θ*_g - θ₀_g‖²`` and ``σ² ← 2L / (M - Σ_g γ_g)`` — the stationarity conditions of the
    Laplace log evidence. Iterated while ``H`` stays positive definite (an exact Hessian may have
    negative directions that a smaller noise would expose); the last valid values are returned.
    """
    gaussian = policy.likelihood == GAUSSIAN
    gidx = layout.group_index()
    groups = len(layout.groups)
    sizes = torch.zeros(groups, dtype=torch.float64).index_add(0, gidx, torch.ones(layout.dim, dtype=torch.float64))
    dev2 = torch.zeros(groups, dtype=torch.float64).index_add(0, gidx, (theta - prior_mean) ** 2)
    fit_value = float(misfit(policy.likelihood, policy.predict(theta, data), data))
    m = n_targets(policy.likelihood, data)
    la, ln = log_alpha.clone(), None if log_noise is None else log_noise.clone()
    last = None
    for _ in range(config.inner_steps):
        alpha = torch.exp(la)
        scale = torch.exp(-2 * ln) if gaussian else torch.ones((), dtype=torch.float64)
        try:
            tr = curv.trace_inverse(scale, alpha, gidx)
        except LaplaceError:
            if last is None:  # not positive definite at the incoming hyperparameters: the MAP is no mode
                raise
            return last
        last = (la, ln)
        gamma = (sizes - alpha * tr).clamp_min(1e-12)
        new_la = torch.log(gamma / dev2.clamp_min(1e-300)).clamp(-30.0, 30.0) if config.optimize_prior else la
        new_ln = ln
        if gaussian and config.optimize_noise:
            residual = 2 * fit_value / max(m - float(gamma.sum()), 1.0)
            new_ln = 0.5 * torch.log(torch.tensor(residual, dtype=torch.float64)).clamp(-30.0, 30.0)
        change = float((new_la - la).abs().max())
        if new_ln is not None:
            change = max(change, float((new_ln - ln).abs()))
        la, ln = new_la, new_ln
        if change < config.tolerance:
            break
    try:
        alpha = torch.exp(la)
        curv.trace_inverse(torch.exp(-2 * ln) if gaussian else torch.ones((), dtype=torch.float64), alpha, gidx)
    except LaplaceError:
        return last
    return la, ln


def _effective_parameters(policy, layout, log_alpha, log_noise, curv) -> float:
    """MacKay's ``γ = d - Σ_g α_g tr_g(H⁻¹)``."""
    scale = torch.exp(-2 * log_noise) if policy.likelihood == GAUSSIAN else torch.ones((), dtype=torch.float64)
    alpha = torch.exp(log_alpha)
    return float(layout.dim - (alpha * curv.trace_inverse(scale, alpha, layout.group_index())).sum())


def fit_laplace(policy: PolicyClass, data: PolicyDataset, config: LaplaceConfig | None = None,
                theta0: torch.Tensor | None = None) -> LaplaceFit:
    """Fit ``policy`` to ``data`` and score it: the MAP, the curvature, the evidence-optimal hyperparameters.

    Args:
        policy: the class.
        data: the decisions it explains.
        config: structure, hyperparameter starts and what to optimise (defaults: :class:`LaplaceConfig`).
        theta0: ``(d,)`` where the MAP fit starts (default: :meth:`PolicyClass.initial`).

    Returns:
        A :class:`LaplaceFit`; ``fit.report`` holds the named terms.
    """
    config = config or LaplaceConfig()
    check_targets(policy.likelihood, data)
    if config.prior_precision <= 0 or config.noise <= 0:
        raise ValueError(f"prior_precision and noise must be positive, got {config.prior_precision}, {config.noise}")
    refit_iter = config.refit_iter or config.max_iter
    if config.max_iter < 1 or refit_iter < 1 or config.inner_steps < 1 or config.hyper_steps < 0:
        raise ValueError("max_iter, refit_iter and inner_steps must be at least 1 and hyper_steps at least 0, got "
                         f"{config.max_iter}, {refit_iter}, {config.inner_steps}, {config.hyper_steps}")
    layout = policy.layout(data)
    structure = config.structure_for(layout.dim)
    prior_mean = policy.prior_mean(layout)
    gidx = layout.group_index()
    log_alpha = torch.full((len(layout.groups),), math.log(config.prior_precision), dtype=torch.float64)
    gaussian = policy.likelihood == GAUSSIAN
    log_noise = torch.tensor(math.log(config.noise), dtype=torch.float64) if gaussian else None

    def hyper():
        scale = float(torch.exp(-2 * log_noise)) if gaussian else 1.0
        return torch.exp(log_alpha)[gidx], scale

    generator = torch.Generator().manual_seed(config.seed)
    alpha_vec, scale = hyper()
    if theta0 is not None:
        starts = [torch.as_tensor(theta0, dtype=torch.float64)]
        if starts[0].shape != (layout.dim,):
            raise ValueError(f"theta0 must be ({layout.dim},) for {policy.name}, got {tuple(starts[0].shape)}")
    else:
        starts = [policy.initial(layout, generator) for _ in range(max(1, config.restarts))]
    best = None
    for start in starts:
        theta, gnorm = _map(policy, layout, data, start, prior_mean, alpha_vec, scale, config.max_iter)
        value = float(scale * misfit(policy.likelihood, policy.predict(theta, data), data)
                      + 0.5 * (alpha_vec * (theta - prior_mean) ** 2).sum())
        if best is None or value < best[0]:
            best = (value, theta, gnorm)
    _, theta, gnorm = best
    optimizing = (config.optimize_prior or (gaussian and config.optimize_noise))
    steps, hyper_converged = 0, not optimizing
    curv = curvature(policy, data, theta, structure)

    def evidence_now() -> float:
        fit_now = misfit(policy.likelihood, policy.predict(theta, data), data).detach()
        return float(log_evidence_terms(policy, layout, data, fit_now, theta, prior_mean, log_alpha, log_noise,
                                        curv)["log_evidence"])

    # the alternation's states, the best kept: where the fixed point is not reached (networks, whose re-fits
    # start at the previous mode), the last state need not be the best one visited
    best = (evidence_now(), theta, log_alpha, log_noise, curv, gnorm, 0)
    while optimizing and steps < config.hyper_steps:
        steps += 1
        new_alpha, new_noise = _update_hyper(policy, layout, data, theta, prior_mean, log_alpha, log_noise, curv,
                                             config)
        change = float((new_alpha - log_alpha).abs().max())
        if new_noise is not None:
            change = max(change, float((new_noise - log_noise).abs()))
        log_alpha, log_noise = new_alpha, new_noise
        alpha_vec, scale = hyper()
        theta, gnorm = _map(policy, layout, data, theta, prior_mean, alpha_vec, scale, refit_iter)
        curv = curvature(policy, data, theta, structure)
        value = evidence_now()
        if value >= best[0]:
            best = (value, theta, log_alpha, log_noise, curv, gnorm, steps)
        if change < config.tolerance:
            hyper_converged = True
            break
    if best[6] != steps:  # an earlier state had the higher evidence
        _, theta, log_alpha, log_noise, curv, gnorm, _ = best
        alpha_vec, scale = hyper()
    if isinstance(curv, DenseCurvature):
        for _ in range(3):
            theta, curv, improved = _newton_polish(policy, layout, data, theta, prior_mean, alpha_vec, scale, curv,
                                                   structure)
            if not improved:
                break
    fit_value = misfit(policy.likelihood, policy.predict(theta, data), data).detach()
    terms = {k: float(v) for k, v in log_evidence_terms(policy, layout, data, fit_value, theta, prior_mean,
                                                         log_alpha, log_noise, curv).items()}
    report = EvidenceReport(
        name=policy.name, likelihood=policy.likelihood, structure=structure, n=len(data), d=layout.dim,
        log_evidence=terms["log_evidence"], log_likelihood=terms["log_likelihood"], log_occam=terms["log_occam"],
        log_prior_volume=terms["log_prior_volume"], log_posterior_volume=terms["log_posterior_volume"],
        log_prior_volume_by_group={g: terms[f"log_prior_volume/{g}"] for g in layout.groups},
        parameters_by_group=layout.group_sizes(),
        prior_precision={g: float(math.exp(v)) for g, v in zip(layout.groups, log_alpha.tolist())},
        noise=None if log_noise is None else float(torch.exp(log_noise)),
        converged=bool(hyper_converged and gnorm < 1e-5), hyper_steps=steps,
        effective_parameters=_effective_parameters(policy, layout, log_alpha, log_noise, curv))
    report.check()
    return LaplaceFit(policy=policy, layout=layout, theta=theta, prior_mean=prior_mean, curvature=curv, report=report)


def laplace_evidence(policy: PolicyClass, data: PolicyDataset, config: LaplaceConfig | None = None) -> EvidenceReport:
    """The :class:`EvidenceReport` of ``policy`` on ``data`` (see :func:`fit_laplace`)."""
    return fit_laplace(policy, data, config).report
