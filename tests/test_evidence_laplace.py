"""Laplace evidence against closed forms: Bayesian linear regression, where the approximation is exact."""

import math

import pytest
import torch
from scipy.optimize import minimize
from wtfg.evidence.classes import LinearContext, StructureOnly
from wtfg.evidence.dataset import PolicyDataset
from wtfg.evidence.laplace import LaplaceConfig, fit_laplace
from wtfg.evidence.reference import (
    linear_regression_log_evidence,
    linear_regression_optimal_precision,
    log_evidence_by_quadrature,
)
from wtfg.evidence.synthetic import SyntheticWorldTask


def regression(n=40, c=3, k=2, noise=0.3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, c, generator=g, dtype=torch.float64)
    w = torch.randn(k, c + 1, generator=g, dtype=torch.float64)
    xa = torch.cat([x, torch.ones(n, 1, dtype=torch.float64)], 1)
    y = xa @ w.T + noise * torch.randn(n, k, generator=g, dtype=torch.float64)
    return PolicyDataset(context=x, actions=y), xa, y


FIXED = dict(optimize_prior=False, optimize_noise=False)


@pytest.mark.parametrize("structure", ["exact", "ggn", "kron"])
@pytest.mark.parametrize("noise", [0.05, 0.3, 1.0])
@pytest.mark.parametrize("alpha", [0.01, 1.0, 30.0])
def test_log_evidence_equals_the_closed_form_marginal_likelihood(structure, noise, alpha):
    data, xa, y = regression(noise=noise)
    report = fit_laplace(LinearContext(), data, LaplaceConfig(structure=structure, prior_precision=alpha, noise=noise,
                                                              **FIXED)).report
    reference = linear_regression_log_evidence(xa, y, alpha, noise)
    assert abs(report.log_evidence - reference) <= 1e-6 * abs(reference)
    assert report.d == xa.shape[1] * y.shape[1]


def test_the_diagonal_structure_is_not_exact_for_correlated_features():
    data, xa, y = regression(noise=0.3)
    report = fit_laplace(LinearContext(), data, LaplaceConfig(structure="diag", noise=0.3, **FIXED)).report
    reference = linear_regression_log_evidence(xa, y, 1.0, 0.3)
    assert abs(report.log_evidence - reference) > 1e-4 * abs(reference)


@pytest.mark.parametrize("noise", [0.1, 0.5])
def test_evidence_optimal_prior_precision_matches_the_closed_form_optimum(noise):
    data, xa, y = regression(noise=noise, seed=3)
    fit = fit_laplace(LinearContext(), data, LaplaceConfig(structure="exact", noise=noise, optimize_noise=False,
                                                           tolerance=1e-11, prior_precision=0.05))
    best = linear_regression_optimal_precision(xa, y, noise)
    alpha = fit.report.prior_precision["weights"]
    assert abs(alpha - best) <= 1e-6 * best
    assert fit.report.converged
    assert abs(fit.report.log_evidence - linear_regression_log_evidence(xa, y, best, noise)) < 1e-8


def test_jointly_optimal_prior_precision_and_noise_match_the_closed_form_optimum():
    data, xa, y = regression(noise=0.4, seed=5)
    fit = fit_laplace(LinearContext(), data, LaplaceConfig(structure="ggn", tolerance=1e-11, hyper_steps=200))
    res = minimize(lambda v: -linear_regression_log_evidence(xa, y, math.exp(v[0]), math.exp(v[1])),
                   x0=[0.0, math.log(0.3)], method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12,
                                                                             "maxiter": 4000})
    assert abs(math.log(fit.report.prior_precision["weights"]) - res.x[0]) < 1e-5
    assert abs(math.log(fit.report.noise) - res.x[1]) < 1e-5
    assert fit.report.log_evidence >= -res.fun - 1e-8


def test_laplace_equals_quadrature_for_a_linear_gaussian_class_and_not_for_a_selector():
    process = SyntheticWorldTask()
    data = process.sample(12, seed=1)
    cfg = LaplaceConfig(structure="exact", prior_precision=4.0, noise=0.5, **FIXED)
    laplace = fit_laplace(StructureOnly(), data, cfg).report.log_evidence
    assert abs(laplace - log_evidence_by_quadrature(StructureOnly(), data, 4.0, noise=0.5)) < 1e-6 * abs(laplace)
    errors = []
    for n in (4, 200):
        choices = process.sample(n, seed=2, form="selector")
        cfg = LaplaceConfig(structure="exact", prior_precision=1.0, **FIXED)
        laplace = fit_laplace(StructureOnly("selector"), choices, cfg).report.log_evidence
        errors.append(abs(laplace - log_evidence_by_quadrature(StructureOnly("selector"), choices, 1.0)))
    assert errors[0] > 1e-3  # a skewed one-parameter posterior: Laplace is visibly off on 4 choices
    assert errors[1] < errors[0]


def test_the_terms_add_up_and_the_prior_volume_splits_by_group():
    data, _, _ = regression()
    r = fit_laplace(LinearContext(), data).report
    assert r.log_evidence == pytest.approx(r.log_likelihood + r.log_posterior_volume - r.log_prior_volume, abs=1e-9)
    assert r.log_occam == pytest.approx(r.log_posterior_volume - r.log_prior_volume, abs=1e-9)
    assert sum(r.log_prior_volume_by_group.values()) == pytest.approx(r.log_prior_volume, abs=1e-9)


def test_same_seed_same_report():
    from wtfg.evidence.classes import EndToEnd

    data = SyntheticWorldTask().sample(15, seed=0)
    a = fit_laplace(EndToEnd(hidden=(3,)), data, LaplaceConfig(seed=4, hyper_steps=2)).report
    b = fit_laplace(EndToEnd(hidden=(3,)), data, LaplaceConfig(seed=4, hyper_steps=2)).report
    assert a == b


def test_bad_configuration_is_named():
    data, _, _ = regression()
    with pytest.raises(ValueError, match="structure"):
        fit_laplace(LinearContext(), data, LaplaceConfig(structure="full"))
    with pytest.raises(ValueError, match="positive"):
        fit_laplace(LinearContext(), data, LaplaceConfig(prior_precision=0.0))
    with pytest.raises(ValueError, match="theta0"):
        fit_laplace(LinearContext(), data, theta0=torch.zeros(3))


def test_docstring_examples_of_the_evidence_package_run():
    import doctest
    import importlib
    import pkgutil

    import wtfg.evidence

    names = ["wtfg.evidence"] + [m.name for m in pkgutil.iter_modules(wtfg.evidence.__path__, "wtfg.evidence.")]
    attempted = 0
    for name in names:
        result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
        assert result.failed == 0, name
        attempted += result.attempted
    assert attempted >= 3


def test_effective_parameters_match_the_eigenvalue_formula():
    data, xa, _ = regression(noise=0.3)
    r = fit_laplace(LinearContext(), data, LaplaceConfig(structure="exact", noise=0.3, **FIXED)).report
    lam = torch.linalg.eigvalsh(xa.T @ xa) / 0.3**2  # per output column; two outputs share it
    assert r.effective_parameters == pytest.approx(2 * float((lam / (lam + 1.0)).sum()), rel=1e-10)
    assert 0 < r.effective_parameters < r.d
