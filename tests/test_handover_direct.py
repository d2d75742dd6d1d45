"""The handover's end-to-end baselines: the flat env, its reward, training and evaluation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

HANDOVER_HORIZON = 30


@pytest.fixture
def direct(handover_env):
    from wtfg.tasks.handover.direct import HandoverDirectEnv

    return HandoverDirectEnv(handover_env)


def test_observation_is_every_entry_of_the_env_observation_flattened(direct):
    from wtfg.tasks.handover.direct import OBSERVATION_KEYS, OBSERVATION_SIZE

    assert set(OBSERVATION_KEYS) == set(direct.env.observation_space.spaces), "an env entry is not observed"
    obs, _ = direct.reset(seed=3)
    raw = direct.env.observation()
    assert obs.shape == (OBSERVATION_SIZE,) and obs.dtype == np.float32
    k = 0
    for key in OBSERVATION_KEYS:
        part = np.asarray(raw[key], dtype=np.float32).reshape(-1)
        assert np.array_equal(obs[k:k + len(part)], part), key
        k += len(part)
    assert k == OBSERVATION_SIZE


def test_reward_is_the_task_factor_rl_reward(direct):
    from wtfg.tasks.handover.rl import HANDOVER_PPO, RewardConfig, obstacle_penalty, potential

    direct.reset(seed=4)
    rng, c = np.random.default_rng(0), RewardConfig()
    before = direct.env.observation()
    rest_z = float(before["object_pos"][2])
    for _ in range(10):
        _, r, terminated, _, _ = direct.step(rng.uniform(-1, 1, 8))
        after = direct.env.observation()
        expected = (HANDOVER_PPO.gamma * potential(after, direct.scenario, rest_z, c)
                    - potential(before, direct.scenario, rest_z, c) - obstacle_penalty(after, direct.scenario, c)
                    + c.success_bonus * terminated)
        assert r == pytest.approx(expected, abs=1e-12)
        before = after


def test_truncates_at_the_horizon_with_the_episode_metrics(direct):
    direct.reset(seed=5)
    rewards, info, steps = [], {}, 0
    while True:
        _, r, terminated, truncated, info = direct.step(np.zeros(8))
        rewards.append(r)
        steps += 1
        if terminated or truncated:
            break
        assert info == {}, "metrics only at the episode's end"
    assert (steps, terminated, truncated) == (HANDOVER_HORIZON, False, True)
    assert info["success"] is False and info["giver_grasped"] is False and info["steps"] == HANDOVER_HORIZON
    assert info["return"] == pytest.approx(sum(rewards))
    assert info["receiver_distance"] > 0.1


def test_same_seed_same_episode(direct):
    def episode():
        obs, _ = direct.reset(seed=6)
        rng, out = np.random.default_rng(1), [obs]
        for _ in range(8):
            o, r, *_ = direct.step(rng.uniform(-1, 1, 8))
            out += [o, np.array([r])]
        return np.concatenate(out)

    assert np.array_equal(episode(), episode())


def test_bad_actions_are_named(handover_env):
    from wtfg.tasks.handover.direct import HandoverDirectEnv

    fresh = HandoverDirectEnv(handover_env)
    with pytest.raises(RuntimeError, match="before reset"):
        fresh.step(np.zeros(8))
    fresh.reset(seed=0)
    with pytest.raises(ValueError, match="8 finite numbers"):
        fresh.step(np.zeros(7))
    with pytest.raises(ValueError, match="8 finite numbers"):
        fresh.step(np.full(8, np.nan))


def test_train_and_run_an_end_to_end_baseline(handover_env, tmp_path):
    from wtfg.tasks.handover.direct import HandoverDirectEnv
    from wtfg.tasks.handover.training import TRAINING

    from wtfg.learning import run_direct_episode, train_task
    from wtfg.training import read_curve

    task = dataclasses.replace(TRAINING, direct_env=lambda: HandoverDirectEnv(handover_env))
    record = train_task(task, "mlp", seed=0, out=tmp_path, iterations=2, frames_per_batch=HANDOVER_HORIZON, envs=1)
    assert record["frames"] == 2 * HANDOVER_HORIZON and record["episodes"] == 2
    curve = read_curve(tmp_path / "curve.csv")
    assert len(curve) == 2
    assert float(curve[-1]["success_rate"]) == 0.0 and float(curve[-1]["giver_grasped_rate"]) == 0.0, "rates"
    info = run_direct_episode(task, "mlp", 7, checkpoint=tmp_path / "model.pt", env=HandoverDirectEnv(handover_env))
    assert info["steps"] == HANDOVER_HORIZON and info["success"] is False
    assert np.isfinite(info["return"])


def test_shipped_baselines_are_offered_to_the_evaluation():
    from wtfg.tasks.handover.task import TASK

    from wtfg.end_to_end import KINDS
    from wtfg.models import load_direct

    shipped = [m for m in TASK.end_to_end if TASK.shipped_model(m).is_file()]
    assert set(shipped) == set(KINDS), "a handover end-to-end model is not shipped"
    for kind in shipped:
        assert kind in TASK.methods
        policy = load_direct("handover", kind, TASK.shipped_model(kind))
        with torch.no_grad():
            mean = policy.distribution(torch.zeros(1, policy.window, 69)).mean
        assert mean.shape == (1, 8) and torch.isfinite(mean).all()


@pytest.mark.slow
def test_the_scripted_expert_through_the_flat_env_succeeds():
    import logging

    from wtfg.tasks.handover.direct import HandoverDirectEnv
    from wtfg.tasks.handover.expert import ScriptedExpert

    logging.getLogger("robosuite").setLevel(logging.ERROR)
    direct = HandoverDirectEnv()
    direct.reset(seed=100)
    expert = ScriptedExpert(100)
    expert.reset(direct.scenario)
    done = False
    while not done:
        _, _, terminated, truncated, info = direct.step(expert.act(direct.env.observation()))
        done = terminated or truncated
    direct.close()
    assert terminated and info["success"] and info["giver_grasped"]
    assert 10.0 < info["return"] < 12.0, "the success bonus plus the shaped progress"
