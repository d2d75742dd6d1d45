"""Learning from demonstrations: split, class weights, supervised selector fit, the expert bonus."""

from __future__ import annotations

import pytest
import torch

from wtfg.modulator import CandidateScorer, ModulatorInput
from wtfg.supervised import ExpertBonus, SupervisedConfig, class_weights, episode_split, fit_selector, one_hot


def test_episode_split_keeps_episodes_whole_and_holds_out_a_fifth():
    episodes = torch.arange(10).repeat_interleave(7)
    train, val = episode_split(episodes, 0.2, seed=0)
    assert (train ^ val).all()
    held = torch.unique(episodes[val])
    assert len(held) == 2
    for e in range(10):
        assert bool(val[episodes == e].all()) or not bool(val[episodes == e].any())
    with pytest.raises(ValueError, match="at least 2 episodes"):
        episode_split(torch.zeros(5), 0.2, 0)


def test_class_weights_are_inverse_frequencies():
    labels = one_hot(torch.tensor([0, 0, 0, 1]), 3)
    w = class_weights(labels)
    assert w[2] == 0  # absent class
    assert float(w[1] / w[0]) == pytest.approx(3.0)
    assert float(w[:2].mean()) == pytest.approx(1.0)


def test_fit_selector_learns_an_imbalanced_expert():
    g = torch.Generator().manual_seed(0)
    S, K = 1200, 4
    cand = torch.randn(S, K, 2, generator=g)
    cand[:, 0, 0] += 1.0  # class 0 is the common answer
    mask = torch.ones(S, K, dtype=torch.bool)
    mask[::3, 3] = False
    label = cand[..., 0].masked_fill(~mask, -1e9).argmax(1)
    ctx = torch.randn(S, 3, generator=g)
    torch.manual_seed(0)
    model = CandidateScorer(3, 2, width=32)
    hist = fit_selector(model, (ctx, cand, mask), one_hot(label, K), torch.arange(S) // 30,
                        SupervisedConfig(epochs=40, batch=64, lr=3e-3))
    assert hist[-1]["val_accuracy"] > 0.9, hist[-1]
    assert hist[-1]["val_loss"] < hist[0]["val_loss"]
    with torch.no_grad():
        assert (model(ctx, cand, mask).argmax(1)[~mask[:, 3]] != 3).all()  # masked candidates never win


def test_fit_selector_rejects_labels_off_the_simplex():
    with pytest.raises(ValueError, match="simplex"):
        fit_selector(CandidateScorer(1, 1), (torch.zeros(4, 1), torch.zeros(4, 2, 1), torch.ones(4, 2, dtype=bool)),
                     torch.ones(4, 2), torch.arange(4))


class _Env:
    def reset(self, seed):
        self.t = 0
        return self._obs()

    def _obs(self):
        return ModulatorInput(torch.zeros(1, 2, 1), torch.zeros(1, 1), torch.zeros(1, 2, 3, 1),
                              torch.ones(1, 2, dtype=torch.bool), torch.ones(1, 2, 3, dtype=torch.bool))

    def expert(self):
        return torch.tensor([2, 0]) if self.t == 0 else torch.tensor([1, 1])

    def step(self, decision):
        self.t += 1
        return self._obs(), torch.tensor([-0.1, -0.1]), self.t >= 2, False, {}


def test_expert_bonus_rewards_each_robot_that_follows_its_label():
    from wtfg.modulator import Decision

    env = ExpertBonus(_Env(), bonus=0.3)
    env.reset(0)
    d = Decision(action=torch.zeros(1, 2, 2), log_prob=torch.zeros(1, 2), entropy=torch.zeros(1, 2),
                 selection=torch.tensor([[2, 1]]))
    _, r, _, _, info = env.step(d)
    assert torch.allclose(r, torch.tensor([0.2, -0.1]))
    _, r, done, _, _ = env.step(d)
    assert torch.allclose(r, torch.tensor([-0.1, 0.2])) and done
    with pytest.raises(TypeError, match="expert"):
        ExpertBonus(object())
