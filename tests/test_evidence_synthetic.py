"""The synthetic world/task process, and the evidence ranking the true factorisation first."""

import json

import pytest
import torch
from torch.func import jacrev
from wtfg.evidence.classes import EndToEnd, StructureOnly, WorldTask
from wtfg.evidence.laplace import LaplaceConfig, fit_laplace
from wtfg.evidence.report import EvidenceTable, evidence_ratio
from wtfg.evidence.study import compare, evidence_curve, standard_classes
from wtfg.evidence.synthetic import SyntheticConfig, SyntheticWorldTask


def test_world_gradients_are_the_autograd_gradients_of_the_goal_costs():
    process = SyntheticWorldTask()
    g = torch.Generator().manual_seed(0)
    x = torch.rand(5, 2, generator=g, dtype=torch.float64)
    psi = torch.rand(5, generator=g, dtype=torch.float64) * 6
    goals = torch.rand(5, 3, 2, generator=g, dtype=torch.float64)
    d = torch.diag(torch.tensor([1.0, process.config.anisotropy], dtype=torch.float64))
    grads = process.world_gradients(x, psi, goals)
    for n in range(5):
        c, s = torch.cos(psi[n]), torch.sin(psi[n])
        rot = torch.stack([torch.stack([c, -s]), torch.stack([s, c])])
        for p in range(3):
            def cost(a, n=n, p=p, rot=rot):
                return 0.5 * ((x[n] + rot @ d @ a - goals[n, p]) ** 2).sum()
            assert torch.allclose(jacrev(cost)(torch.zeros(2, dtype=torch.float64)), grads[n, p], atol=1e-12)


def test_the_true_class_at_the_true_parameters_leaves_only_the_demonstrator_noise():
    process = SyntheticWorldTask(SyntheticConfig(noise=0.2))
    data = process.sample(4000, seed=1)
    residual = data.actions - process.true_class().predict(process.true_parameters(), data)
    assert abs(float(residual.mean())) < 0.02
    assert float(residual.std()) == pytest.approx(0.2, rel=0.05)


def test_selector_choices_follow_the_true_softmax():
    process = SyntheticWorldTask()
    data = process.sample(6000, seed=2, form="selector")
    probs = torch.softmax(process.true_class("selector").predict(process.true_parameters("selector"), data), -1)
    counts = torch.bincount(data.choices, minlength=3).to(torch.float64)
    assert torch.allclose(counts / len(data), probs.mean(0), atol=0.02)


def test_same_seed_same_data_and_bad_options_are_named():
    a, b = SyntheticWorldTask().sample(20, seed=4), SyntheticWorldTask().sample(20, seed=4)
    assert torch.equal(a.actions, b.actions) and torch.equal(a.raw, b.raw)
    with pytest.raises(ValueError, match="form"):
        SyntheticWorldTask().sample(3, form="discrete")
    with pytest.raises(ValueError, match="n_paths"):
        SyntheticConfig(n_paths=1)


def test_the_map_of_the_true_class_recovers_the_true_task_parameters():
    process = SyntheticWorldTask()
    data = process.sample(200, seed=0)
    fit = fit_laplace(process.true_class(), data)
    p = process.config.n_paths
    # softmax ignores a shift common to every path's logit row: compare the centred κ rows, and Ξ's rows
    error = (fit.theta - process.true_parameters()).reshape(p + 3, -1)
    assert (error[:p] - error[:p].mean(0)).abs().max() < 0.3
    assert error[p:].abs().max() < 0.05
    assert error[:p].mean(0).abs().max() > 0.1  # the shift itself is not identified (the prior picks the smallest)
    assert fit.report.noise == pytest.approx(process.config.noise, rel=0.15)


def fast_classes(form="continuous"):
    return [StructureOnly(form), WorldTask(form, "context", name="world/task"), WorldTask(form, "none"),
            EndToEnd(form, hidden=(6,))]


@pytest.mark.parametrize("form", ["continuous", "selector"])
def test_the_evidence_ranks_the_true_factorisation_first_on_enough_data(form, tmp_path):
    data = SyntheticWorldTask().sample(100 if form == "continuous" else 300, seed=0, form=form)
    table = compare(fast_classes(form), data, LaplaceConfig(hyper_steps=8))
    assert table.ranking()[0] == "world/task"
    json_path, md_path = table.write(tmp_path, reference="world/task")
    saved = json.loads(json_path.read_text())
    assert saved["ranking"][0] == "world/task"
    assert "| world/task |" in md_path.read_text()
    for ratio in table.ratios("world/task"):
        assert ratio.terms_sum == pytest.approx(ratio.log_ratio, abs=1e-9)
        assert ratio.log_ratio > 0


def test_evidence_ratio_terms_sum_to_the_log_evidence_difference():
    data = SyntheticWorldTask().sample(40, seed=3)
    a = fit_laplace(WorldTask(), data, LaplaceConfig(hyper_steps=3)).report
    b = fit_laplace(EndToEnd(hidden=(4,)), data, LaplaceConfig(hyper_steps=3, structure="kron")).report
    r = evidence_ratio(a, b)
    assert r.prior_volume + r.fit + r.posterior_volume == pytest.approx(a.log_evidence - b.log_evidence, abs=1e-9)
    assert r.paper_approximation == pytest.approx(r.log_ratio - r.posterior_volume, abs=1e-9)
    assert r.prior_volume == pytest.approx(b.log_prior_volume - a.log_prior_volume)
    with pytest.raises(ValueError, match="same data"):
        evidence_ratio(a, fit_laplace(WorldTask(), data.head(10), LaplaceConfig(hyper_steps=2)).report)
    with pytest.raises(ValueError, match="N differ"):
        EvidenceTable([a, fit_laplace(WorldTask(), data.head(10), LaplaceConfig(hyper_steps=2)).report])


def test_evidence_curve_finds_where_the_true_factorisation_takes_the_lead(tmp_path):
    # A weak task signal under large noise: the constant modulator explains small datasets as well
    # with fewer parameters; the context dependence pays for itself once the data reveal it.
    process = SyntheticWorldTask(SyntheticConfig(noise=1.0, task_scale=0.3, xi_scale=0.1))
    data = process.sample(400, seed=0)
    classes = [WorldTask("continuous", "context", name="world/task"), WorldTask("continuous", "none")]
    curve = evidence_curve(classes, data, [10, 400], LaplaceConfig(hyper_steps=6), progress=False)
    assert curve.winners() == ["world/task[none]", "world/task"]
    assert curve.crossover("world/task") == 400
    assert curve.crossover("world/task[none]") is None
    curve.write(tmp_path)
    assert json.loads((tmp_path / "evidence_curve.json").read_text())["winners"][-1] == "world/task"


@pytest.mark.slow
def test_crossover_of_the_standard_classes_on_the_default_process():
    data = SyntheticWorldTask().sample(200, seed=0)
    curve = evidence_curve(standard_classes(), data, [3, 10, 30, 100, 200], progress=False)
    assert curve.crossover("world/task") is not None
