"""Task-scale evidence classes: the project's networks as likelihoods, their curvature against the exact GGN."""

import numpy as np
import pytest
import torch
from torch import nn
from wtfg.evidence import LaplaceConfig, PolicyDataset, fit_laplace
from wtfg.evidence.curvature import curvature
from wtfg.evidence.networks import EndToEndClass, ModulatorClass, NetworkClass

from wtfg.modulator import ModulatorInput, PathModulator


class _Tiny(nn.Module):
    """A shared-weight layer over positions, self-attention (fused projections) with a layer norm, a head:
    every kind of block the task networks have, small enough for the exact GGN (``need_weights`` keeps the
    attention off the fused kernel, whose backward ``torch.func`` batches slowly)."""

    def __init__(self, features=3, width=4, paths=3):
        super().__init__()
        self.embed = nn.Linear(features, width)
        self.attention = nn.MultiheadAttention(width, num_heads=2, batch_first=True)
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, paths)
        self.unused = nn.Linear(2, 2)  # the likelihood never reads it: left out of θ

    def forward(self, data):
        x = torch.tanh(self.embed(data.raw.view(len(data), 2, -1)))
        x = self.norm(x + self.attention(x, x, x, need_weights=True)[0])
        return self.head(x.mean(1))


class TinyClass(NetworkClass):
    def __init__(self, prior_seed=0):
        super().__init__("tiny", prior_seed=prior_seed)

    def build(self, data):
        return _Tiny()


def _tiny_data(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    return PolicyDataset(context=torch.zeros(n, 1), choices=torch.randint(0, 3, (n,), generator=g),
                         gradients=torch.randn(n, 3, 2, generator=g), raw=torch.randn(n, 6, generator=g))


def _block_index(layout, names):
    return torch.cat([torch.arange(layout.slices[b].start, layout.slices[b].stop) for b in names])


def test_affine_maps_are_kfac_blocks_norms_dense_and_unused_parameters_left_out():
    data = _tiny_data()
    layout = TinyClass().layout(data)
    kinds = {b.name: b.kind for b in layout.blocks}
    assert kinds["attention.in_proj"] == "linear"  # attention's fused projection, called inside F.mha
    assert kinds["attention.out_proj"] == "linear"
    assert kinds["embed"] == kinds["head"] == "linear"
    assert kinds["norm.weight"] == kinds["norm.bias"] == "dense"
    assert not any(b.startswith("unused") for b in kinds)
    assert layout.groups == ("network/embed", "network/attention", "network/norm", "network/head")


def test_the_flat_parameters_give_the_modules_own_outputs():
    data = _tiny_data()
    cls = TinyClass()
    layout = cls.layout(data)
    theta = cls.initial(layout, torch.Generator().manual_seed(1))
    built = cls._get(data)
    with torch.no_grad():
        assert torch.allclose(cls.predict(theta, data), built.module(data), atol=1e-12)


def test_layer_norm_blocks_of_kron_are_the_exact_ggn_and_kfac_is_exact_on_one_row():
    cls, data = TinyClass(), _tiny_data()
    layout = cls.layout(data)
    theta = cls.initial(layout, torch.Generator().manual_seed(2))
    exact = curvature(cls, data, theta, "ggn").dense()
    kron = curvature(cls, data, theta, "kron")
    norms = _block_index(layout, [b.name for b in layout.blocks if b.kind == "dense"])
    sub = exact[norms][:, norms]
    assert torch.allclose(kron.dense()[norms][:, norms], sub, rtol=1e-9, atol=1e-12 * float(sub.abs().max()))
    # one row and a layer applied at one position: G ⊗ A is that row's GGN block exactly
    one = data.head(1)
    exact1 = curvature(cls, one, theta, "ggn").dense()
    kron1 = curvature(cls, one, theta, "kron").dense()
    head = _block_index(layout, ["head"])
    assert torch.allclose(kron1[head][:, head], exact1[head][:, head], rtol=1e-9, atol=1e-14)
    # the diagonal structure is the GGN's diagonal
    diag = curvature(cls, data, theta, "diag").dense().diagonal()
    assert torch.allclose(diag, exact.diagonal(), rtol=1e-9, atol=1e-14)


def test_kron_and_diag_log_determinants_against_the_exact_one_at_the_map():
    """The data's information ``log|C + α I| - log|α I|`` (α = 1) of the two scalable structures against the
    exact GGN's at the MAP of a small network. Measured here: exact 147, kron 290 (+97 %), diag 437
    (+197 %): both drop the couplings between blocks and so over-count the information (Fischer's
    inequality, for a block-diagonal part of a positive definite matrix), K-FAC by half as much."""
    cls, data = TinyClass(), _tiny_data(n=80)
    fit = fit_laplace(cls, data, LaplaceConfig(structure="diag", optimize_prior=False, max_iter=300))
    layout, theta = fit.layout, fit.theta
    alpha = torch.ones(len(layout.groups), dtype=torch.float64)
    gidx, one = layout.group_index(), torch.ones((), dtype=torch.float64)
    info = {s: float(curvature(cls, data, theta, s).logdet(one, alpha, gidx)) for s in ("ggn", "kron", "diag")}
    assert 0 < info["ggn"] < info["kron"] < info["diag"], info
    assert (info["kron"] - info["ggn"]) / info["ggn"] < 1.5, info
    assert (info["kron"] - info["ggn"]) < 0.75 * (info["diag"] - info["ggn"]), info


def test_every_classs_map_fit_is_reproducible_from_its_seed():
    data = _tiny_data(n=30)
    config = LaplaceConfig(max_iter=50, hyper_steps=2)
    torch.manual_seed(123)  # the caller's random state does not matter
    a = fit_laplace(TinyClass(), data, config)
    torch.manual_seed(456)
    b = fit_laplace(TinyClass(), data, config)
    c = fit_laplace(TinyClass(prior_seed=1), data, config)
    assert torch.equal(a.theta, b.theta) and a.report.log_evidence == b.report.log_evidence
    assert not torch.equal(a.theta, c.theta)
    fresh = TinyClass()
    assert torch.equal(a.prior_mean, fresh.prior_mean(fresh.layout(data)))


def test_the_prior_is_centred_on_the_seeded_initialisation_where_the_fit_starts():
    data = _tiny_data(n=30)
    cls = TinyClass()
    layout = cls.layout(data)
    theta0 = cls.prior_mean(layout)
    other = TinyClass(prior_seed=1)
    assert not torch.equal(theta0, other.prior_mean(other.layout(data)))
    assert torch.equal(cls.initial(layout, torch.Generator().manual_seed(9)), theta0)
    fit = fit_laplace(cls, data, LaplaceConfig(max_iter=100, hyper_steps=3))
    assert torch.equal(fit.prior_mean, theta0)


def _team_data(n=24, robots=2, paths=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    path_mask = torch.rand(n, robots, paths, generator=g) > 0.3
    path_mask[:, :, 0] = True
    robot = torch.randint(0, robots, (n,), generator=g)
    available = path_mask[torch.arange(n), robot]
    choices = torch.stack([torch.multinomial(available[i].float(), 1, generator=g)[0] for i in range(n)])
    inputs = {"robots": torch.randn(n, robots, 5, generator=g), "context": torch.randn(n, 5, generator=g),
              "paths": torch.randn(n, robots, paths, 4, generator=g), "robot_mask": torch.ones(n, robots, dtype=bool),
              "path_mask": path_mask, "robot": robot}
    return PolicyDataset(context=torch.zeros(n, 1), choices=choices, available=available,
                         gradients=inputs["paths"][torch.arange(n), robot, :, :2],
                         raw=torch.randn(n, 8 * 3, generator=g), inputs=inputs)


def test_the_world_task_class_is_the_modulators_selector():
    data = _team_data()
    cls = ModulatorClass(lambda: PathModulator(5, 5, 4, steepest_prior=None))
    layout = cls.layout(data)
    names = {b.name: b.kind for b in layout.blocks}
    assert names["modulator.attention.self_attn.in_proj"] == "linear"
    assert not any(".head.gain" in b for b in names)  # the gain head does not explain a path choice
    assert {g.split("/")[1] for g in layout.groups} == {"path_encoder", "robot_branch", "context_branch", "fusion",
                                                         "attention", "head"}
    theta = cls.initial(layout, torch.Generator().manual_seed(0))
    module = cls._get(data).module.modulator
    x = data.inputs
    inp = ModulatorInput(x["robots"], x["context"], x["paths"], x["robot_mask"], x["path_mask"])
    with torch.no_grad():
        own = torch.log_softmax(module.path_logits(inp)[torch.arange(len(data)), x["robot"]], -1)
        ours = torch.log_softmax(cls.predict(theta, data), -1)
    assert torch.allclose(own.exp(), ours.exp(), atol=1e-10)
    assert layout.dim > 100_000
    config = LaplaceConfig(max_iter=5, refit_iter=2, hyper_steps=1)  # its fit reproducible whatever the random state
    torch.manual_seed(1)
    first = fit_laplace(cls, data, config)
    torch.manual_seed(2)
    again = fit_laplace(ModulatorClass(lambda: PathModulator(5, 5, 4, steepest_prior=None)), data, config)
    assert torch.equal(first.theta, again.theta) and first.report.log_evidence == again.report.log_evidence


def test_the_window_lstm_is_torchs_lstm_with_its_gates_as_affine_maps():
    from wtfg.evidence.networks import WindowLSTM

    torch.manual_seed(0)
    ours, reference = WindowLSTM(5, 7).double(), nn.LSTM(5, 7, batch_first=True).double()
    with torch.no_grad():
        ours.input_gates.weight.copy_(reference.weight_ih_l0)
        ours.input_gates.bias.copy_(reference.bias_ih_l0)
        ours.hidden_gates.weight.copy_(reference.weight_hh_l0)
        ours.hidden_gates.bias.copy_(reference.bias_hh_l0)
    x = torch.randn(4, 6, 5, dtype=torch.float64)
    assert torch.allclose(ours(x), reference(x)[0][:, -1], atol=1e-12, rtol=0)


@pytest.mark.parametrize("kind", ["mlp", "transformer", "lstm"])
def test_end_to_end_classes_read_the_raw_window(kind):
    data = _team_data()
    cls = EndToEndClass(kind, window=8)
    layout = cls.layout(data)
    theta = cls.initial(layout, torch.Generator().manual_seed(0))
    out = cls.predict(theta, data)
    assert out.shape == (len(data), 4)
    assert bool((out[~data.available] < -1e3).all())
    c = curvature(cls, data, theta, "kron")
    assert c.dim == layout.dim
    if kind == "lstm":  # every parameter sits in an affine map: all K-FAC blocks
        assert {b.kind for b in layout.blocks} == {"linear"}
    with pytest.raises(ValueError, match="window of 5"):
        EndToEndClass(kind, window=5).layout(data)


def test_jacobian_chunks_bound_the_batched_backward_and_leave_the_curvature_unchanged(monkeypatch):
    """``jacrev`` pulls all ``rows·K`` directions back through a chunk at once (memory ∝ rows²): the chunks
    shrink with the activations the forward pass saves per row, and the curvature does not depend on them."""
    import wtfg.evidence.curvature as curv

    data = _team_data()
    cls = EndToEndClass("transformer", window=8)  # its learned positions: a dense block by Jacobians
    layout = cls.layout(data)
    theta = cls.initial(layout, torch.Generator().manual_seed(0))
    per_row = curv._activations_per_row(cls, data, theta)
    assert per_row > 8 * 16  # at least its window of embedded observations
    sizes = [s.stop - s.start for s in curv._chunks(568, 8, 512, per_row=16_880)]
    assert max(sizes) == 12 and sum(sizes) == 568  # the handover transformer's: 12 rows, not all 568
    whole = curvature(cls, data, theta, "kron")
    monkeypatch.setattr(curv, "BACKWARD_BUDGET", 1)  # one row per chunk
    assert [s.stop - s.start for s in curv._chunks(len(data), 4, 512, per_row)] == [1] * len(data)
    chunked = curvature(cls, data, theta, "kron")
    position = _block_index(layout, ["encoder.position"])
    a, b = whole.dense()[position][:, position], chunked.dense()[position][:, position]
    assert float(a.abs().max()) > 0
    assert torch.allclose(a, b, rtol=1e-10, atol=1e-14 * float(a.abs().max()))


def _search_env():
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.modulated import SearchModulatorEnv

    return SearchModulatorEnv(targets=(2, 3), env=SearchConfig(max_steps=25))


def test_decisions_recorded_through_the_search_graph(tmp_path):
    import warnings

    from wtfg.evidence.decisions import (
        Decisions,
        ExpertBehaviour,
        ModulatorBehaviour,
        SteepestBehaviour,
        record_decisions,
    )

    warnings.filterwarnings("ignore", category=UserWarning)
    env = _search_env()
    aicon = record_decisions(env, SteepestBehaviour(), [3, 4], window=4)
    data = aicon.dataset()
    assert len(aicon.episodes) == 2 and len(data) == len(aicon) > 10
    p = data.inputs["paths"].shape[2]
    assert data.inputs["paths"].shape == (len(data), 1, p, 4) and p == 3  # padded to the largest count's targets
    assert data.raw.shape == (len(data), 4 * 235)
    # AICON's rows choose the steepest available path of the features the modulator saw
    g = data.inputs["paths"][:, 0, :, :2].norm(dim=-1).masked_fill(~data.available, -1)
    assert torch.equal(data.choices, g.argmax(-1))
    expert = record_decisions(env, ExpertBehaviour(), [3, 4], window=4).dataset()
    assert bool(expert.available[torch.arange(len(expert)), expert.choices].all())
    first = record_decisions(env, ModulatorBehaviour(_same_modulator(), greedy=False, seed=5), [3])
    again = record_decisions(env, ModulatorBehaviour(_same_modulator(), greedy=False, seed=5), [3])
    assert (first.arrays["choices"] == again.arrays["choices"]).all()  # same weights, same seed, same rows
    path = aicon.save(tmp_path / "aicon.npz")
    back = Decisions.load(path)
    assert back.window == 4 and all((back.arrays[k] == aicon.arrays[k]).all() for k in aicon.arrays)
    replicate = aicon.resample(0)
    assert set(replicate.arrays["episode"]) <= {0, 1}


def _same_modulator():
    from wtfg.tasks.search.modulated import modulator

    torch.manual_seed(0)
    return modulator(steepest_prior=None)


def test_known_narrow_policies_acting_through_the_search_graph_are_explained_by_their_own_class():
    """The sanity check in the fast suite: the same check as below with narrow networks (modulator width 16,
    path embedding 8; end-to-end MLP of width 16 on a 2-frame window) on 183 decisions each (10 episodes of
    25 steps). Measured: world/task -64.0 against structure-only -97.6 and end-to-end -103.2 on the modulator's
    data; end-to-end -85.6 against structure-only -99.1 on the scorer's. The margin asked, 5 nats, is what
    fits differing only in their L-BFGS iterations moved the evidence by (NETWORK_FIT's note). About 1 minute."""
    import warnings

    from wtfg.evidence import known_policy_check
    from wtfg.evidence.networks import EndToEndClass
    from wtfg.tasks.search.modulated import CONTEXT_FEATURES, PATH_FEATURES, ROBOT_FEATURES

    from wtfg.modulator import PathModulator

    warnings.filterwarnings("ignore", category=UserWarning)

    def narrow():
        return PathModulator(ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES, hidden=16, path_embedding=8)

    studies = known_policy_check(_search_env(), narrow, list(range(50, 60)), [],
                                 end_to_end=EndToEndClass("mlp", window=2, hidden=16))
    for generator, studied in (("world/task", "world/task data"), ("end-to-end[mlp]", "end-to-end data")):
        table = studies[studied].curve.tables[-1]
        assert table.reports[0].n > 150
        first, second = table.ranking()[:2]
        assert first == generator, table.to_markdown()
        assert table[first].log_evidence - table[second].log_evidence > 5.0, table.to_markdown()


@pytest.mark.slow
def test_known_policies_acting_through_the_search_graph_are_explained_by_their_own_class():
    """The sanity check that can fail: decisions of a modulator with fixed weights are best explained by
    world/task, those of an end-to-end scorer with fixed weights by end-to-end. 183 decisions each (10
    episodes of 25 steps); measured with NETWORK_FIT (3 min, 1 thread): world/task -100.0 against structure-only
    -102.9 and end-to-end -105.3 on the first, end-to-end -98.9 against world/task -101.0 and structure-only
    -103.3 on the second (the margins are small at this N; at ~580 decisions they are 53 and 30 nats,
    results/development/evidence_scale/search). Slow."""
    import warnings

    from wtfg.evidence import known_policy_check
    from wtfg.tasks.search.modulated import modulator

    warnings.filterwarnings("ignore", category=UserWarning)
    studies = known_policy_check(_search_env(), lambda: modulator(steepest_prior=None), list(range(50, 60)), [],
                                 config=None)  # NETWORK_FIT
    wt, e2e = studies["world/task data"].curve.tables[-1], studies["end-to-end data"].curve.tables[-1]
    print(wt.to_markdown(), e2e.to_markdown())
    assert wt.ranking()[0] == "world/task", wt.to_markdown()
    assert e2e.ranking()[0] == "end-to-end[mlp]", e2e.to_markdown()


def test_pressure_plate_decisions_give_one_row_per_deciding_robot():
    import warnings

    from wtfg.evidence.decisions import SteepestBehaviour, record_decisions
    from wtfg.tasks.pressure_plate.config import PressurePlateConfig
    from wtfg.tasks.pressure_plate.modulated import PressurePlateModulatorEnv
    from wtfg.tasks.pressure_plate.training import PressurePlateDirectEnv

    warnings.filterwarnings("ignore", category=UserWarning)
    env = PressurePlateModulatorEnv(robots=(3,), env=PressurePlateConfig(max_steps=12))
    decisions = record_decisions(env, SteepestBehaviour(), [7], window=2)
    data = decisions.dataset()
    assert set(decisions.arrays["robot"].tolist()) == {0, 1, 2}
    assert data.inputs["robots"].shape[1] == 3 and data.inputs["paths"].shape[1] == 3
    assert bool(data.available[torch.arange(len(data)), data.choices].all())
    assert data.raw.shape[1] == 2 * PressurePlateDirectEnv(robots=(3,)).observation_size


def test_the_fit_reports_the_best_state_of_its_alternation():
    """More alternations can only raise the reported evidence: each run visits the states of the shorter one
    (same start, same updates) and reports the best of them."""
    data = _tiny_data(n=40)
    values = [fit_laplace(TinyClass(), data, LaplaceConfig(max_iter=40, refit_iter=5, hyper_steps=k))
              .report.log_evidence for k in (0, 1, 3, 6)]
    assert all(b >= a - 1e-9 for a, b in zip(values, values[1:])), values
    assert values[-1] > values[0], values


def test_handover_decisions_are_the_policys_choices_and_the_selector_class_reads_them(tmp_path):
    """One short AICON episode through the handover graph: a row per arm and kept step, AICON's steepest
    candidate as the choice, the LD selector's input; the three task-scale classes fit it, reproducibly."""
    import warnings

    from wtfg.evidence import ArmSelectorClass, StructureOnly
    from wtfg.tasks.handover.config import EnvConfig
    from wtfg.tasks.handover.evidence import HandoverDecisions, record_handover_decisions
    from wtfg.tasks.handover.learned import CHOICES, FEATURES, STAY, selector

    warnings.filterwarnings("ignore", category=UserWarning)
    with pytest.raises(ValueError, match="every"):
        record_handover_decisions("aicon", [0], every=0)
    decisions = record_handover_decisions("aicon", [11], window=2, every=2, env=EnvConfig(horizon=20))
    a = decisions.arrays
    assert len(decisions) > 10 and set(a["arm"].tolist()) == {0, 1} and (a["step"] % 2 == 0).all()
    assert a["features"].shape == (len(decisions), FEATURES) and a["mask"].shape == (len(decisions), CHOICES)
    assert (a["choices"] < 3).all()  # AICON follows a real path, never a nullspace direction or "stay"
    norms = np.linalg.norm(a["gradients"][:, :3], axis=2)  # the gated real path gradients, which the features
    assert np.allclose(norms, a["features"][:, 28:31])  # end with (before the context): AICON's is the largest
    valid = a["mask"][:, :3].astype(bool)
    assert (a["choices"] == np.where(valid, norms, -1.0).argmax(1)).all()
    assert not a["gradients"][:, 3:].any()  # nullspace directions and "stay" carry no gradient
    data = decisions.dataset()
    assert data.n_paths == STAY + 1 and bool(data.available[:, STAY].all())
    assert data.raw.shape[1] % 2 == 0 and data.inputs["features"].shape == (len(data), FEATURES)
    back = HandoverDecisions.load(decisions.save(tmp_path / "aicon.npz"))
    assert all((back.arrays[k] == a[k]).all() for k in a)
    config = LaplaceConfig(max_iter=20, refit_iter=5, hyper_steps=2)
    for cls in (StructureOnly("selector"), ArmSelectorClass(selector), EndToEndClass("mlp", window=2, hidden=8)):
        first, again = fit_laplace(cls, data, config), fit_laplace(cls, data, config)
        assert torch.equal(first.theta, again.theta) and first.report.log_evidence == again.report.log_evidence
    with pytest.raises(Exception, match="inputs"):
        ArmSelectorClass(selector).layout(_tiny_data())


def test_a_known_handover_policy_samples_its_networks_choices_reproducibly():
    """The handover's known generators (the sanity check's data): a fixed network scores each arm's candidates and
    "stay" and the choice is sampled at a temperature. Near zero temperature the recorded choice is the network's
    own argmax over the valid choices, for a selector on the features and for an end-to-end MLP on the window;
    the same seed gives the same decisions, another seed others."""
    import warnings

    from wtfg.evidence import ArmSelectorClass
    from wtfg.tasks.handover.config import EnvConfig
    from wtfg.tasks.handover.evidence import SampledSelectorPolicy, record_handover_decisions
    from wtfg.tasks.handover.learned import selector

    warnings.filterwarnings("ignore", category=UserWarning)
    env = EnvConfig(horizon=16)
    with pytest.raises(TypeError, match="callable"):
        record_handover_decisions(3, [0])
    probe = record_handover_decisions("aicon", [11], window=2, every=2, env=env).dataset()
    torch.manual_seed(5)
    scorers = {"world-task": ArmSelectorClass(selector).build(probe),
               "end-to-end": EndToEndClass("mlp", window=2, hidden=8).build(probe)}
    for kind, scorer in scorers.items():
        def known(driver, temperature=1e-6, seed=0, scorer=scorer):
            return SampledSelectorPolicy(scorer, driver, temperature=temperature, seed=seed, window=2)

        decisions = record_handover_decisions(known, [11], window=2, every=2, env=env, name=kind)
        a = decisions.arrays
        assert decisions.behaviour == kind and len(decisions) > 5
        rows = PolicyDataset(context=torch.zeros(len(decisions), 1), choices=torch.as_tensor(a["choices"]),
                             gradients=torch.zeros(len(decisions), a["mask"].shape[1], 3),
                             available=torch.as_tensor(a["mask"]).bool(), raw=torch.as_tensor(a["raw"]),
                             inputs={"features": torch.as_tensor(a["features"])})
        with torch.no_grad():
            own = scorer(rows).argmax(1)
        assert (own.numpy() == a["choices"]).all(), kind
        warm = [record_handover_decisions(lambda d, s=s: known(d, temperature=1.0, seed=s), [11], window=2,
                                          every=2, env=env).arrays["choices"] for s in (0, 0, 1)]
        assert np.array_equal(warm[0], warm[1]) and not np.array_equal(warm[0], warm[2]), kind
