"""End-to-end baselines: every encoder is causal over its window and trains; direct PPO improves a toy task."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wtfg.end_to_end import KINDS, DirectPolicy, DirectPPO, HistoryEncoder, SelectiveSSM
from wtfg.ppo import PPOConfig
from wtfg.training import train


class PointEnv:
    """A 1-D point must reach a target: obs (position, target), action velocity, reward −|error|."""

    def reset(self, seed=None):
        rng = np.random.default_rng(seed)
        self.x, self.target, self.t = 0.0, float(rng.uniform(-1, 1)), 0
        return np.array([self.x, self.target]), {}

    def step(self, action):
        self.x += 0.2 * float(np.clip(action[0], -1, 1))
        self.t += 1
        return np.array([self.x, self.target]), -abs(self.x - self.target), False, self.t >= 10, {}


@pytest.mark.parametrize("kind", ["rnn", "mamba", "transformer"])
def test_sequence_encoders_are_causal(kind):
    torch.manual_seed(0)
    enc = HistoryEncoder(kind, 3, window=6)
    x = torch.randn(2, 6, 3)
    if kind == "mamba":  # the whole output sequence: step t must not see steps after t
        block = SelectiveSSM(3)
        y = block(x)
        x2 = x.clone()
        x2[:, 4:] += 10.0
        y2 = block(x2)
        assert torch.allclose(y[:, :4], y2[:, :4], atol=1e-6) and not torch.allclose(y[:, 4:], y2[:, 4:])
    out = enc(x)
    assert out.shape == (2, 64) and torch.isfinite(out).all()
    x3 = x.clone()
    x3[:, 0] += 5.0  # the oldest step still matters
    assert not torch.allclose(enc(x3), out)


def test_unknown_encoder_is_named_in_the_error():
    with pytest.raises(ValueError, match="choose one of mlp, rnn, mamba, transformer"):
        HistoryEncoder("lstm", 2, 4)


@pytest.mark.parametrize("kind", KINDS)
def test_every_baseline_runs_a_ppo_iteration(kind, tmp_path):
    torch.manual_seed(0)
    ppo = DirectPPO(DirectPolicy(kind, 2, 1, window=4), PPOConfig(frames_per_batch=20, minibatch=10, epochs=1))
    curve = train(ppo, PointEnv(), 1, tmp_path, seed=0)
    assert len(curve) == 1 and np.isfinite(float(curve[0]["policy_loss"]))


def test_direct_ppo_improves_the_point_task(tmp_path):
    torch.manual_seed(0)
    ppo = DirectPPO(DirectPolicy("mlp", 2, 1, window=2),
                    PPOConfig(lr_policy=3e-3, lr_critic=3e-3, frames_per_batch=400, minibatch=100, epochs=5))

    def greedy_return():
        env, total = PointEnv(), 0.0
        from wtfg.end_to_end import History

        for s in range(500, 520):
            obs, _ = env.reset(seed=s)
            hist = History(2)
            w, done = hist.reset(obs), False
            while not done:
                obs, r, term, trunc, _ = env.step(ppo.act(w, greedy=True))
                w, done, total = hist.push(obs), term or trunc, total + r
        return total / 20

    before = greedy_return()
    train(ppo, PointEnv(), 15, tmp_path, seed=0)
    after = greedy_return()
    assert after > before + 0.5, (before, after)
