"""The four curvature structures agree where they must, and the policy classes and datasets behave."""

import pytest
import torch
from torch.func import jacrev
from wtfg.evidence.classes import EndToEnd, LinearContext, StructureOnly, WorldTask
from wtfg.evidence.curvature import curvature
from wtfg.evidence.dataset import DatasetError, PolicyDataset
from wtfg.evidence.likelihoods import misfit
from wtfg.evidence.synthetic import SyntheticWorldTask


def linear_data(n=30, c=3, k=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, c, generator=g, dtype=torch.float64)
    return PolicyDataset(context=x, actions=torch.randn(n, k, generator=g, dtype=torch.float64))


def theta_for(policy, data, seed=1):
    return 0.5 * torch.randn(policy.layout(data).dim, generator=torch.Generator().manual_seed(seed),
                             dtype=torch.float64)


def test_exact_ggn_and_kron_are_one_matrix_for_a_linear_gaussian_model():
    data = linear_data()
    policy = LinearContext()
    theta = theta_for(policy, data)
    exact = curvature(policy, data, theta, "exact").dense()
    for structure in ("ggn", "kron"):
        assert torch.allclose(curvature(policy, data, theta, structure).dense(), exact, atol=1e-10), structure
    assert not torch.allclose(curvature(policy, data, theta, "diag").dense(), exact, atol=1e-3)


def test_diagonal_is_exact_for_a_diagonal_model():
    # structure-only gains: action axis k depends on gain k alone, so the Hessian is diagonal
    data = SyntheticWorldTask().sample(30, seed=0)
    policy = StructureOnly()
    theta = theta_for(policy, data)
    exact = curvature(policy, data, theta, "exact").dense()
    assert torch.count_nonzero(exact - torch.diag(exact.diagonal())) == 0
    for structure in ("diag", "kron", "ggn"):
        assert torch.allclose(curvature(policy, data, theta, structure).dense(), exact, atol=1e-12), structure


def test_exact_hessian_matches_finite_differences_of_the_gradient():
    process = SyntheticWorldTask()
    data = process.sample(20, seed=0)
    policy = WorldTask("continuous", "context")
    theta = theta_for(policy, data)

    def grad(t):
        return jacrev(lambda u: misfit(policy.likelihood, policy.predict(u, data), data))(t)

    exact = curvature(policy, data, theta, "exact").dense()
    eps = 1e-6
    fd = torch.stack([(grad(theta + eps * e) - grad(theta - eps * e)) / (2 * eps)
                      for e in torch.eye(len(theta), dtype=torch.float64)], 1)
    assert torch.allclose(exact, 0.5 * (fd + fd.T), atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("form", ["continuous", "selector"])
def test_ggn_differs_from_the_exact_hessian_off_the_linear_case(form):
    data = SyntheticWorldTask().sample(25, seed=0, form=form)
    policy = EndToEnd(form, hidden=(4,))
    theta = theta_for(policy, data)
    exact = curvature(policy, data, theta, "exact").dense()
    ggn = curvature(policy, data, theta, "ggn").dense()
    assert (exact - ggn).abs().max() > 1e-3
    assert torch.linalg.eigvalsh(ggn).min() > -1e-9  # a GGN is positive semidefinite


@pytest.mark.parametrize("form", ["continuous", "selector"])
def test_kron_equals_the_ggn_diagonal_blocks_on_one_example(form):
    data = SyntheticWorldTask().sample(1, seed=3, form=form)
    policy = EndToEnd(form, hidden=(5, 4))
    theta = theta_for(policy, data)
    ggn = curvature(policy, data, theta, "ggn").dense()
    kron = curvature(policy, data, theta, "kron").dense()
    layout = policy.layout(data)
    for block in layout.blocks:
        s = layout.slices[block.name]
        assert torch.allclose(kron[s, s], ggn[s, s], atol=1e-10), block.name
    assert kron[layout.slices["net.0"], layout.slices["net.1"]].abs().max() == 0
    assert torch.allclose(curvature(policy, data, theta, "diag").dense().diagonal(), ggn.diagonal(), atol=1e-12)


def test_kron_keeps_a_dense_block_for_non_layer_parameters():
    data = SyntheticWorldTask().sample(10, seed=0)
    policy = WorldTask("continuous", "none")
    theta = theta_for(policy, data)
    assert torch.allclose(curvature(policy, data, theta, "kron").dense(), curvature(policy, data, theta, "ggn").dense(),
                          atol=1e-12)


def test_logdet_of_every_structure_is_that_of_its_dense_matrix():
    data = SyntheticWorldTask().sample(15, seed=0)
    policy = EndToEnd(hidden=(3,))
    theta = theta_for(policy, data)
    gidx = policy.layout(data).group_index()
    scale, alpha = torch.tensor(4.0, dtype=torch.float64), torch.tensor([0.7], dtype=torch.float64)
    for structure in ("ggn", "kron", "diag"):
        c = curvature(policy, data, theta, structure)
        h = scale * c.dense() + alpha[0] * torch.eye(c.dim, dtype=torch.float64)
        assert float(c.logdet(scale, alpha, gidx)) == pytest.approx(float(torch.linalg.slogdet(h)[1]), abs=1e-8)
        assert float(c.trace_inverse(scale, alpha, gidx)[0]) == pytest.approx(float(torch.linalg.inv(h).trace()),
                                                                              rel=1e-9)


def test_structure_only_follows_the_steepest_available_path():
    data = SyntheticWorldTask().sample(30, seed=0)
    out = StructureOnly().predict(torch.tensor([2.0, 3.0], dtype=torch.float64), data)
    norms = data.gradients.norm(dim=-1).masked_fill(~data.available, -1)
    best = data.gradients[torch.arange(30), norms.argmax(1)]
    assert torch.allclose(out, -best * torch.tensor([2.0, 3.0], dtype=torch.float64))
    logits = StructureOnly("selector").predict(torch.tensor([1.0], dtype=torch.float64),
                                               SyntheticWorldTask().sample(30, seed=0, form="selector"))
    assert bool((logits[~data.available] < -1e3).all())


def test_the_aicon_corner_of_the_admissible_law_is_the_gradient_sum_at_identity():
    data = SyntheticWorldTask().sample(8, seed=0)
    policy = WorldTask("continuous", "none")
    out = policy.predict(torch.zeros(policy.layout(data).dim, dtype=torch.float64), data)  # κ uniform, Ξ = I
    kappa = data.available / data.available.sum(1, keepdim=True)
    assert torch.allclose(out, -(kappa.unsqueeze(-1) * data.gradients).sum(1))


def test_dataset_errors_name_the_tensor_and_the_fix():
    x = torch.zeros(4, 2)
    with pytest.raises(DatasetError, match="targets"):
        PolicyDataset(context=x)
    with pytest.raises(DatasetError, match="actions"):
        PolicyDataset(context=x, actions=torch.zeros(3, 2))
    with pytest.raises(DatasetError, match="NaN"):
        PolicyDataset(context=x, actions=torch.full((4, 2), float("nan")))
    with pytest.raises(DatasetError, match="unavailable"):
        PolicyDataset(context=x, choices=torch.tensor([0, 1, 0, 0]), gradients=torch.zeros(4, 2, 2),
                      available=torch.tensor([[True, True], [True, False], [True, True], [True, True]]))
    with pytest.raises(DatasetError, match="index"):
        PolicyDataset(context=x, choices=torch.tensor([0, 5, 0, 0]), gradients=torch.zeros(4, 2, 2))
    with pytest.raises(DatasetError, match="raw"):
        EndToEnd().layout(PolicyDataset(context=x, actions=torch.zeros(4, 2)))
    with pytest.raises(DatasetError, match="choices"):
        from wtfg.evidence.laplace import fit_laplace
        fit_laplace(StructureOnly("selector"), SyntheticWorldTask().sample(4))


def test_the_closed_form_2x2_exponential_is_rules_spd_with_its_hessian():
    from wtfg.evidence.classes import symmetric_exp

    from wtfg.rules import spd

    def sym(u):
        return torch.stack([torch.stack([u[0], u[1]]), torch.stack([u[1], u[2]])])

    for u in (torch.zeros(3, dtype=torch.float64), torch.tensor([1e-5, -2e-5, 3e-5], dtype=torch.float64),
              torch.tensor([0.7, -1.3, 0.2], dtype=torch.float64)):
        assert torch.allclose(symmetric_exp(sym(u)), spd(sym(u)), atol=1e-13)
        ours = jacrev(jacrev(lambda v: (symmetric_exp(sym(v)) ** 2).sum()))(u)
        ref = jacrev(jacrev(lambda v: (spd(sym(v)) ** 2).sum()))(u)
        assert torch.allclose(ours, ref, atol=1e-10)


def test_from_steps_stacks_action_paths_and_rejects_mixed_graphs():
    from wtfg.paths import ActionPaths, GradientPath

    a = (GradientPath(("g", "x", "v")), GradientPath(("h", "x", "v")))
    b = (GradientPath(("g", "x", "v")), GradientPath(("k", "x", "v")))
    g = torch.arange(4.0).reshape(2, 2)
    steps = [ActionPaths("v", a, g, torch.tensor([True, True])),
             ActionPaths("v", a, 2 * g, torch.tensor([False, True]))]
    data = PolicyDataset.from_steps(steps, context=torch.zeros(2, 1), choices=torch.tensor([0, 1]))
    assert torch.equal(data.gradients[1], 2 * g.double())
    assert data.available.tolist() == [[True, True], [False, True]]
    with pytest.raises(DatasetError, match="other gradient paths"):
        PolicyDataset.from_steps([steps[0], ActionPaths("v", b, g, torch.tensor([True, True]))],
                                 context=torch.zeros(2, 1), choices=torch.tensor([0, 1]))
