"""Action rules: steepest path, the admissible modulated law, selector + gain, nullspace candidates."""

import pytest
import torch

from wtfg.paths import ActionPaths, GradientPath
from wtfg.rules import (
    candidate_directions,
    descend,
    modulated_step,
    nullspace_directions,
    selector_step,
    simplex,
    spd,
    steepest,
    steepest_step,
)


def _paths(grads, available=None) -> ActionPaths:
    g = torch.as_tensor(grads, dtype=torch.float64)
    avail = torch.ones(len(g), dtype=torch.bool) if available is None else torch.as_tensor(available)
    return ActionPaths("a", tuple(GradientPath(("g", f"x{i}", "a")) for i in range(len(g))), g, avail)


@pytest.mark.parametrize("seed", range(5))
def test_steepest_picks_the_largest_norm_available_path(seed):
    gen = torch.Generator().manual_seed(seed)
    g = torch.randn(6, 3, generator=gen, dtype=torch.float64)
    avail = torch.tensor([True, False, True, True, False, True])
    i = steepest(_paths(g, avail))
    norms = g.norm(dim=1)
    assert avail[i]
    assert all(norms[i] >= norms[j] for j in range(6) if avail[j])


def test_steepest_with_no_available_path_gives_a_zero_step():
    p = _paths([[1.0, 2.0]], [False])
    assert steepest(p) is None
    assert torch.equal(steepest_step(p, 3.0), torch.zeros(2, dtype=torch.float64))


@pytest.mark.parametrize("seed", range(5))
def test_modulated_law_with_one_hot_kappa_and_identity_xi_is_the_steepest_rule(seed):
    gen = torch.Generator().manual_seed(seed)
    g = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    p = _paths(g)
    i = steepest(p)
    kappa = torch.nn.functional.one_hot(torch.tensor(i), 5).to(torch.float64)
    w = 0.7
    step = modulated_step(g, kappa, w * torch.eye(2, dtype=torch.float64))
    assert torch.allclose(step, steepest_step(p, w), atol=1e-15)
    a0 = torch.tensor([0.3, -0.2], dtype=torch.float64)
    assert torch.allclose(descend(a0, step), a0 - w * g[i])
    assert torch.allclose(descend(a0, step, incremental=False), -w * g[i])


@pytest.mark.parametrize("seed", range(10))
def test_xi_is_symmetric_positive_definite_for_any_input(seed):
    gen = torch.Generator().manual_seed(seed)
    z = 5.0 * torch.randn(4, 4, generator=gen, dtype=torch.float64)  # not even symmetric
    xi = spd(z)
    assert torch.allclose(xi, xi.T, atol=1e-12)
    assert torch.linalg.eigvalsh(xi).min() > 0
    assert torch.allclose(spd(torch.zeros(3, 3, dtype=torch.float64)), torch.eye(3, dtype=torch.float64))


def test_kappa_lies_on_the_simplex_and_ignores_unavailable_paths():
    logits = torch.tensor([2.0, -1.0, 0.5, 3.0], dtype=torch.float64)
    k = simplex(logits, torch.tensor([True, True, True, False]))
    assert torch.isclose(k.sum(), torch.tensor(1.0, dtype=torch.float64))
    assert k[3] == 0 and (k >= 0).all()
    assert torch.equal(simplex(logits, torch.zeros(4, dtype=torch.bool)), torch.zeros(4, dtype=torch.float64))


def test_selector_step_scales_the_chosen_path():
    p = _paths([[1.0, 0.0], [0.0, 2.0]], [True, False])
    assert torch.equal(selector_step(p, 0, 2.5), torch.tensor([2.5, 0.0], dtype=torch.float64))
    assert torch.equal(selector_step(p, 1, 2.5), torch.zeros(2, dtype=torch.float64))


@pytest.mark.parametrize("d", [2, 3, 5])
def test_nullspace_directions_are_unit_and_orthogonal_to_the_gradient(d):
    g = torch.randn(d, generator=torch.Generator().manual_seed(d), dtype=torch.float64)
    n = nullspace_directions(g)
    assert n.shape == (2 * (d - 1), d)
    assert torch.allclose(n @ g, torch.zeros(len(n), dtype=torch.float64), atol=1e-12)
    assert torch.allclose(n.norm(dim=1), torch.ones(len(n), dtype=torch.float64))
    basis = n[0::2]
    assert torch.allclose(basis @ basis.T, torch.eye(d - 1, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(n[1::2], -basis)


def test_handover_candidates_are_three_paths_and_four_nullspace_directions():
    p = _paths([[0.0, 0.0, 3.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [True, True, True])
    dirs, valid = candidate_directions(p, n_real=3)
    assert dirs.shape == (7, 3)
    assert valid.tolist() == [True, True, False, True, True, True, True]  # the zero path is invalid
    assert torch.allclose(dirs[3:, 2], torch.zeros(4, dtype=torch.float64), atol=1e-12)  # ⟂ steepest (z)
