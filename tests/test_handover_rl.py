"""Handover RL: the shaped reward, the joint PPO's advantages and update, seeded episodes, training and resume.

The reward and PPO tests need no simulator (hand-made states, scripted episodes); the episode and
training tests run a few 10-15-step episodes.
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from wtfg.tasks.handover.learned import CHOICES, FEATURES, STAY
from wtfg.tasks.handover.obstacles import Box
from wtfg.tasks.handover.rl import (
    HANDOVER_PPO,
    JointCritic,
    JointPPO,
    RewardConfig,
    handover_points,
    joint_selector,
    obstacle_penalty,
    potential,
    scaled_log_norm,
    step_reward,
)

WALL = Box("reference", (0.02, 0.0, 0.98), (0.13, 0.03, 0.18))
SCENARIO = SimpleNamespace(obstacles=[WALL])
REST_Z = 0.82


def _truth(ee_g, ee_r, obj, gp_g=None, gp_r=None, grasping=(False, False), success=False) -> dict:
    obj = np.asarray(obj, float)
    gp_g = obj + [0, 0, 0.01] if gp_g is None else np.asarray(gp_g, float)
    gp_r = obj + [0, 0.05, 0.01] if gp_r is None else np.asarray(gp_r, float)
    return {"ee_pos": np.array([ee_g, ee_r], float), "object_pos": obj, "grasp_points": np.stack([gp_g, gp_r]),
            "grasping": np.array(grasping), "success": np.array(success)}


def _stages() -> list[dict]:
    """A handover's states in order: each one a step further than the one before."""
    rest = np.array([0.0, -0.3, REST_Z])
    hp = handover_points(SCENARIO)[1]
    far_r = [0.0, 0.5, 1.2]
    return [
        _truth([0.0, -0.3, 1.3], far_r, rest),  # giver far above the object
        _truth([0.0, -0.3, 0.95], far_r, rest),  # closer
        _truth(rest + [0, 0, 0.01], far_r, rest, grasping=(True, False)),  # grasped
        _truth(rest + [0, 0, 0.09], far_r, rest + [0, 0, 0.08], grasping=(True, False)),  # lifted 8 cm
        _truth(hp + [0, 0, 0.01], far_r, hp, grasping=(True, False)),  # at the handover point
        _truth(hp + [0, 0, 0.01], hp + [0, 0.15, 0.01], hp, grasping=(True, False)),  # receiver near
        _truth(hp + [0, 0, 0.01], hp + [0, 0.05, 0.01], hp, grasping=(True, True)),  # both hold it
    ]


def test_potential_rises_at_every_stage_of_a_handover():
    phi = [potential(s, SCENARIO, REST_Z) for s in _stages()]
    assert all(b > a for a, b in zip(phi, phi[1:])), phi


def test_lifting_without_a_grasp_and_dropping_the_object_earn_nothing():
    stages = _stages()
    knocked = dict(stages[3], grasping=np.array([False, False]))  # up in the air but nobody holds it
    assert potential(knocked, SCENARIO, REST_Z) < potential(stages[2], SCENARIO, REST_Z)
    # dropping a lifted object is a negative reward
    assert step_reward(stages[4], dict(stages[1]), SCENARIO, REST_Z, 0.99) < 0


def test_step_reward_is_the_discounted_potential_difference_plus_the_bonus():
    a, b = _stages()[5], _stages()[6]
    cfg = RewardConfig()
    shaping = 0.99 * potential(b, SCENARIO, REST_Z) - potential(a, SCENARIO, REST_Z)
    assert step_reward(a, b, SCENARIO, REST_Z, 0.99) == pytest.approx(shaping - obstacle_penalty(b, SCENARIO))
    won = dict(b, success=np.array(True))
    assert step_reward(a, won, SCENARIO, REST_Z, 0.99) == pytest.approx(
        shaping - obstacle_penalty(b, SCENARIO) + cfg.success_bonus)


def test_obstacle_penalty_grows_from_the_margin_to_the_surface():
    cfg = RewardConfig()
    top = WALL.center[2] + WALL.half_size[2]
    far = [0.0, 0.5, 1.3]

    def pen(z):
        return obstacle_penalty(_truth([WALL.center[0], WALL.center[1], z], far, [0.0, -0.3, REST_Z]), SCENARIO)

    assert pen(top + cfg.obstacle_margin + 0.01) == 0.0
    assert pen(top + 0.5 * cfg.obstacle_margin) == pytest.approx(0.5 * cfg.obstacle)
    assert pen(top) == pytest.approx(cfg.obstacle) and pen(top - 0.05) == pytest.approx(cfg.obstacle)


def test_gradient_norms_enter_on_a_log_scale():
    assert np.allclose(scaled_log_norm([0.0, 1e-12, 1e-6, 1.0]), [0.0, 0.0, 0.5, 1.0])


class _ScriptedEpisodes:
    """Stands in for :class:`SelectorEpisodes`: fixed features, actions sampled from the selector.

    Reward 1 at each step where the giver chose candidate ``good``; episodes of ``T`` steps, the
    odd-numbered ones terminated, the rest truncated.
    """

    def __init__(self, T: int = 6, good: int = 2):
        self.T, self.good = T, good
        self.features = torch.randn(T + 1, 2, FEATURES, generator=torch.Generator().manual_seed(3))
        self.masks = torch.ones(T + 1, 2, CHOICES, dtype=torch.bool)
        self.masks[:, 1, :3] = False  # some receiver candidates invalid

    def play(self, state_dict, seeds, sample_seeds):
        model = joint_selector(None)  # random features: no gradient norms for a prior to read
        model.load_state_dict(state_dict)
        out = []
        for s, z in zip(seeds, sample_seeds):
            g = torch.Generator().manual_seed(z)
            with torch.no_grad():
                p = model(self.features[: self.T], self.masks[: self.T]).probs
            a = torch.multinomial(p.reshape(-1, CHOICES), 1, generator=g).view(self.T, 2)
            rewards = (a[:, 0] == self.good).float()
            out.append({"features": self.features, "masks": self.masks, "actions": a, "rewards": rewards,
                        "terminated": s % 2 == 1, "success": False, "grasped": True,
                        "steps": self.T})
        return out


def test_joint_ppo_advantages_are_the_textbook_gae_of_each_episode():
    torch.manual_seed(0)
    ppo = JointPPO(joint_selector(None), JointCritic(), HANDOVER_PPO)
    eps = _ScriptedEpisodes()
    batch = ppo.collect(eps, 10, itertools.count(0), torch.Generator().manual_seed(0))
    assert len(batch.actions) == 4 * eps.T  # a group of four episodes fills 10 frames
    with torch.no_grad():
        v = ppo.critic(eps.features).numpy()
    gamma, lam = HANDOVER_PPO.gamma, HANDOVER_PPO.lam
    for e in range(4):
        terminated = e % 2 == 1
        r = batch.actions[e * eps.T:(e + 1) * eps.T, 0].eq(eps.good).float().numpy()
        values = v.copy()
        if terminated:
            values[-1] = 0.0  # nothing follows a terminal state; a truncated one bootstraps
        adv, running = np.zeros(eps.T), 0.0
        for t in reversed(range(eps.T)):
            delta = r[t] + gamma * values[t + 1] - values[t]
            running = delta + gamma * lam * running
            adv[t] = running
        got = batch.advantages[e * eps.T:(e + 1) * eps.T].numpy()
        assert np.allclose(got, adv, atol=1e-5), (e, got, adv)
        assert np.allclose(batch.targets[e * eps.T:(e + 1) * eps.T].numpy(), adv + values[:-1], atol=1e-5)
    # the old log-probabilities are the joint ones: the sum over both arms
    with torch.no_grad():
        lp = ppo.selector(batch.features, batch.masks).log_prob(batch.actions).sum(-1)
    assert torch.allclose(lp, batch.log_probs, atol=1e-6)
    assert not ppo.selector(batch.features, batch.masks).probs[:, 1, :3].gt(1e-6).any()  # masked stays masked


def test_joint_ppo_learns_to_prefer_the_rewarded_candidate():
    torch.manual_seed(0)
    ppo = JointPPO(joint_selector(None), JointCritic(), replace(HANDOVER_PPO, lr_policy=3e-3, minibatch=24))
    eps = _ScriptedEpisodes(T=12, good=2)
    g = torch.Generator().manual_seed(0)
    seeds = itertools.count(0)

    def p_good():
        with torch.no_grad():
            return float(ppo.selector(eps.features[:-1], eps.masks[:-1]).probs[:, 0, eps.good].mean())

    before = p_good()
    for _ in range(15):
        ppo.update(ppo.collect(eps, 40, seeds, g), g)
    assert p_good() > max(0.5, 3 * before), (before, p_good())


HANDOVER_HORIZON = 12


@pytest.fixture(scope="module")
def short_env(handover_env):
    return handover_env


def test_sampled_episodes_are_seeded_and_their_rewards_come_from_the_frames(short_env):
    from wtfg.tasks.handover.episodes import HandoverEpisodes
    from wtfg.tasks.handover.rl import play_episode

    torch.manual_seed(0)
    state = joint_selector().state_dict()
    eps = HandoverEpisodes({"env": short_env.config}, env=short_env)
    a = play_episode(state, 100, 7, episodes=eps)
    b = play_episode(state, 100, 7, episodes=eps)
    c = play_episode(state, 100, 8, episodes=eps)
    assert a["steps"] == 12 and a["features"].shape == (13, 2, FEATURES) and a["masks"].shape == (13, 2, CHOICES)
    assert torch.equal(a["actions"], b["actions"]) and torch.equal(a["rewards"], b["rewards"])
    assert not torch.equal(a["actions"], c["actions"])  # other sampling noise, other choices
    assert torch.isfinite(a["rewards"]).all() and not a["terminated"]
    assert a["masks"][:, :, STAY].all()  # "stay" is always a choice
    assert bool(a["masks"][:-1].gather(2, a["actions"].unsqueeze(-1)).all())  # only valid choices are taken


def test_training_writes_a_loadable_selector_and_resumes_to_the_same_curve(tmp_path):
    pytest.importorskip("robosuite")
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.rl import train_rl

    from wtfg.models import load_policy
    from wtfg.training import read_curve

    cfg = replace(HANDOVER_PPO, frames_per_batch=20, minibatch=20, epochs=2)
    small = EnvConfig(horizon=8)
    first = train_rl(tmp_path / "a", 0, iterations=1, config=cfg, workers=1, env_config=small)
    assert first["iterations"] == 1 and first["frames"] == 4 * 8 and first["episodes"] == 4
    resumed = train_rl(tmp_path / "a", 0, iterations=2, config=cfg, workers=1, env_config=small)
    straight = train_rl(tmp_path / "b", 0, iterations=2, config=cfg, workers=1, env_config=small)
    assert resumed["iterations"] == straight["iterations"] == 2
    ra, rb = read_curve(tmp_path / "a" / "curve.csv"), read_curve(tmp_path / "b" / "curve.csv")
    for key in ("frames", "episodes", "mean_return", "policy_loss", "success_rate", "grasp_rate"):
        assert [r[key] for r in ra] == [r[key] for r in rb], key
    model = load_policy(joint_selector, "handover", "rl", tmp_path / "a" / "model.pt")
    other = load_policy(joint_selector, "handover", "rl", tmp_path / "b" / "model.pt")
    for k, v in model.state_dict().items():
        assert torch.equal(v, other.state_dict()[k]), k
    assert (tmp_path / "a" / "curve.png").is_file()


def test_steepest_prior_makes_the_untrained_selector_choose_the_steepest_valid_path():
    from wtfg.tasks.handover.rl import GRADIENT_NORMS, SteepestJointSelector

    from wtfg.modulator import JointSelector

    torch.manual_seed(0)
    x = torch.randn(64, 2, FEATURES) * 0.1
    norms = 10.0 ** torch.empty(64, 2, 3).uniform_(-11, -4)
    x[..., GRADIENT_NORMS] = torch.as_tensor(scaled_log_norm(norms.numpy()), dtype=torch.float32)
    mask = torch.ones(64, 2, CHOICES, dtype=torch.bool)
    mask[::3, 0, 0] = False  # the first real path of the giver invalid on some steps
    model = joint_selector(1e3)
    assert isinstance(model, SteepestJointSelector)
    greedy = model(x, mask).probs.argmax(-1)
    # exhaustive reference: the largest gradient norm among the valid real paths
    best = norms.masked_fill(~mask[..., :3], -1.0).argmax(-1)
    assert torch.equal(greedy, best)
    plain = joint_selector(None)
    assert type(plain) is JointSelector and not torch.equal(plain(x, mask).probs.argmax(-1), best)
    with pytest.raises(ValueError, match="positive"):
        joint_selector(0.0)


def test_fit_joint_reproduces_a_rule_for_both_arms():
    from wtfg.tasks.handover.rl import fit_joint

    torch.manual_seed(0)
    x = torch.randn(2000, 2, FEATURES)
    mask = torch.ones(2000, 2, CHOICES, dtype=torch.bool)
    mask[:, 1, 0] = False
    # the rule: the giver takes the sign pattern of two features, the receiver "stay" or candidate 1
    y = torch.stack([(x[:, 0, 0] > 0).long() * 2 + (x[:, 0, 1] > 0).long(),
                     torch.where(x[:, 1, 2] > 0, torch.tensor(STAY), torch.tensor(1))], dim=1)
    model = joint_selector(None)
    before = float((model(x, mask).probs.argmax(-1) == y).float().mean())
    fit_joint(model, x[:1600], mask[:1600], y[:1600], epochs=60)
    with torch.no_grad():
        after = float((model(x[1600:], mask[1600:]).probs.argmax(-1) == y[1600:]).float().mean())
    assert after > 0.9 and after > before + 0.4, (before, after)


def test_training_from_the_ld_selector_records_the_fit_and_resumes(tmp_path):
    pytest.importorskip("robosuite")
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.rl import train_rl

    from wtfg.models import shipped_model

    cfg = replace(HANDOVER_PPO, frames_per_batch=16, minibatch=16, epochs=1, critic_warmup=1)
    kw = dict(config=cfg, workers=1, env_config=EnvConfig(horizon=6), init=shipped_model("handover", "ld"),
              distill_episodes=3)
    first = train_rl(tmp_path, 0, iterations=1, **kw)
    assert first["distill_episodes"] == 3 and first["distill_steps"] == 3 * 6
    assert 0.0 <= first["held_out_agreement"] <= 1.0 and (tmp_path / "distill.json").is_file()
    resumed = train_rl(tmp_path, 0, iterations=2, **kw)  # reads distill.json, does not refit
    assert resumed["iterations"] == 2 and resumed["fit_loss"] == first["fit_loss"]


def test_shipped_rl_selector_runs_as_a_policy_and_counts_its_choices(short_env, tmp_path):
    from wtfg.tasks.handover.episodes import HandoverEpisodes
    from wtfg.tasks.handover.task import TASK

    from wtfg.episodes import run_episodes

    task = replace(TASK, episodes=lambda configs: HandoverEpisodes(configs, env=short_env))
    s = run_episodes(task, "rl", {"env": short_env.config}, tmp_path, episodes=1, seed=100, plot=False)
    r = s["episodes"][0]
    assert r["steps"] == 12 and np.isfinite(r["receiver_distance"]) and len(s["outputs"]["logs"]) == 1
    assert sum(r["choices"]["giver"].values()) > 0  # it moved the giver along candidates
    assert all(sum(r["choices"][arm].values()) <= 12 for arm in ("giver", "receiver"))  # "stay" is no candidate


@pytest.mark.slow
def test_training_does_not_depend_on_the_number_of_workers(tmp_path):
    pytest.importorskip("robosuite")
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.rl import train_rl

    from wtfg.training import read_curve

    cfg = replace(HANDOVER_PPO, frames_per_batch=20, minibatch=20, epochs=1)
    for w in (1, 2):
        train_rl(tmp_path / f"w{w}", 0, iterations=2, config=cfg, workers=w, env_config=EnvConfig(horizon=8))
    a, b = read_curve(tmp_path / "w1" / "curve.csv"), read_curve(tmp_path / "w2" / "curve.csv")
    assert [(r["mean_return"], r["policy_loss"]) for r in a] == [(r["mean_return"], r["policy_loss"]) for r in b]
