"""Handover RL: the shaped reward, the selector MDP and its masks, MaskablePPO on the joint selector, resume.

The reward, prior and PPO tests need no simulator (hand-made states, a toy masked env); the
episode and training tests run a few 6-12-step episodes.
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from wtfg.tasks.handover.learned import CHOICES, FEATURES, STAY
from wtfg.tasks.handover.obstacles import Box
from wtfg.tasks.handover.rl import (
    HANDOVER_PPO,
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


class _ToyEnv(gym.Env):
    """The selector's spaces on fixed random features: reward 1 when the giver chooses ``good``.

    Some receiver choices are masked invalid; episodes of ``T`` steps, truncated.
    """

    def __init__(self, T: int = 8, good: int = 2):
        from wtfg.tasks.handover.rl import ACTION_SPACE, OBSERVATION_SPACE

        self.observation_space, self.action_space = OBSERVATION_SPACE, ACTION_SPACE
        self.T, self.good = T, good
        self.x = torch.randn(2 * FEATURES, generator=torch.Generator().manual_seed(3)).numpy()
        self.mask = np.ones((2, CHOICES), bool)
        self.mask[1, :3] = False
        self.invalid = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.x, {}

    def action_masks(self):
        return self.mask.reshape(-1)

    def step(self, action):
        self.t += 1
        self.invalid += int(not self.mask[1, int(action[1])])
        return self.x, float(int(action[0]) == self.good), False, self.t >= self.T, {}


def test_maskable_ppo_learns_the_rewarded_choice_and_never_takes_a_masked_one():
    from sb3_contrib import MaskablePPO
    from wtfg.tasks.handover.rl import SelectorNet, greedy_choices

    env = _ToyEnv()
    model = MaskablePPO(SelectorNet, env, learning_rate=3e-3, n_steps=64, batch_size=32, n_epochs=4,
                        policy_kwargs={"steepest_prior": None}, seed=0, device="cpu")
    x, m = torch.as_tensor(env.x)[None], torch.as_tensor(env.action_masks())[None]

    def p_good():
        with torch.no_grad():
            return float(model.policy.get_distribution(x, action_masks=m).distributions[0].probs[0, env.good])

    before = p_good()
    model.learn(1280)
    assert p_good() > max(0.5, 3 * before), (before, p_good())
    assert env.invalid == 0  # every sampled receiver choice was a valid one
    assert int(greedy_choices(model.policy, x, m)[0, 0]) == env.good


def test_selector_ppo_fits_the_critic_at_its_own_learning_rate():
    """SB3 gives every parameter one rate; SelectorPPO keeps the table's critic rate beside the actor's."""
    from wtfg.tasks.handover.rl import SelectorNet, SelectorPPO

    env = _ToyEnv()
    model = SelectorPPO(SelectorNet, env, learning_rate=1e-4, n_steps=32, batch_size=32, n_epochs=1,
                        policy_kwargs={"steepest_prior": 5.0, "critic_lr_scale": 3.0}, seed=0, device="cpu")
    actor_group, critic_group = model.policy.optimizer.param_groups
    actor = {id(p) for p in model.policy.actor_parameters()}
    assert {id(p) for p in actor_group["params"]} == actor and model.policy.log_beta is not None
    assert {id(p) for p in critic_group["params"]} == {id(p) for p in model.policy.parameters()} - actor
    assert {id(p) for p in model.policy.value_net.parameters()} <= {id(p) for p in critic_group["params"]}
    assert model.policy.optimizer.defaults["eps"] == 1e-8 and not model.policy.ortho_init  # JointPPO's optimiser
    model.learn(64)  # SB3 resets the rates at each update
    assert actor_group["lr"] == pytest.approx(1e-4) and critic_group["lr"] == pytest.approx(3e-4)
    with pytest.raises(ValueError, match="critic_lr_scale"):
        SelectorPPO(SelectorNet, env, policy_kwargs={"critic_lr_scale": 0.0}, device="cpu")


HANDOVER_HORIZON = 12


@pytest.fixture(scope="module")
def short_env(handover_env):
    return handover_env


def test_selector_env_is_a_gymnasium_env_whose_rewards_come_from_the_frames(short_env):
    # gymnasium's passive checks on valid actions (its check_env samples unmasked, invalid ones)
    from gymnasium.utils.passive_env_checker import (
        check_action_space,
        check_observation_space,
        env_reset_passive_checker,
        env_step_passive_checker,
    )
    from wtfg.tasks.handover.episodes import HandoverEpisodes
    from wtfg.tasks.handover.rl import SelectorEnv

    env = SelectorEnv(episodes=HandoverEpisodes({"env": short_env.config}, env=short_env))
    check_observation_space(env.observation_space)
    check_action_space(env.action_space)
    first, _ = env_reset_passive_checker(env, seed=100)
    obs, _ = env.reset(seed=100)
    assert np.array_equal(first, obs)  # the seed gives the scenario
    assert obs.shape == (2 * FEATURES,) and env.action_masks().shape == (2 * CHOICES,)
    rng, steps, returns, done, info = np.random.default_rng(0), 0, 0.0, False, {}
    while not done:
        m = env.action_masks().reshape(2, CHOICES)
        assert m[:, STAY].all()  # "stay" is always a choice
        a = [rng.choice(np.flatnonzero(m[i])) for i in range(2)]
        obs, r, terminated, truncated, info = env_step_passive_checker(env, a)
        assert np.isfinite(r) and np.isfinite(obs).all()
        returns, steps, done = returns + r, steps + 1, terminated or truncated
    assert steps == HANDOVER_HORIZON and truncated and not terminated
    assert info["steps"] == steps and info["return"] == pytest.approx(returns) and info["success"] is False
    env.reset(seed=100)
    bad = np.flatnonzero(~env.action_masks().reshape(2, CHOICES)[0])
    if len(bad):
        with pytest.raises(ValueError, match="one valid choice per arm"):
            env.step([bad[0], STAY])


def test_selector_env_plays_the_evaluations_episode(short_env):
    """The MDP PPO trains on is the episode the evaluation plays: same choices, same frames, same end."""
    from wtfg.tasks.handover.episodes import HandoverEpisodes
    from wtfg.tasks.handover.rl import JointSelectorPolicy, SelectorEnv, greedy_choices, load_selector

    from wtfg.episodes import play

    net = load_selector()
    eps = HandoverEpisodes({"env": short_env.config}, env=short_env)
    policy = JointSelectorPolicy(net)
    ep = play(eps, policy, 101)
    played = [f.ground_truth for f in ep.rollout.frames]
    env = SelectorEnv(episodes=eps)
    obs, _ = env.reset(seed=101)
    stepped, done, choices = [env._truth], False, []
    while not done:
        a = greedy_choices(net, torch.as_tensor(obs)[None], torch.as_tensor(env.action_masks())[None])[0]
        choices.append(a.tolist())
        obs, _, terminated, truncated, info = env.step(a.numpy())
        stepped.append(env._truth)
        done = terminated or truncated
    assert info["success"] == bool(ep.metrics["success"]) and info["steps"] == len(played) - 1
    assert len(choices) == len(policy.records)
    assert len(stepped) == len(played)
    for a, b in zip(stepped, played):  # the whole true state, both arms' end-effectors included
        assert a.keys() == b.keys() and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)
    assert not np.allclose(stepped[0]["ee_pos"], stepped[-1]["ee_pos"])  # the arms moved


def test_training_writes_a_loadable_selector_is_seeded_and_resumes(tmp_path):
    pytest.importorskip("robosuite")
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.rl import FORMAT, load_selector, train_rl

    from wtfg.training import read_curve

    cfg = replace(HANDOVER_PPO, frames_per_batch=16, minibatch=16, epochs=2)
    kw = dict(config=cfg, envs=1, env_config=EnvConfig(horizon=8))
    first = train_rl(tmp_path / "a", 0, iterations=1, **kw)
    assert first["iterations"] == 1 and first["frames"] == 16 and first["episodes"] == 2
    assert first["trainer"] == "sb3-contrib MaskablePPO"
    resumed = train_rl(tmp_path / "a", 0, iterations=2, **kw)
    assert resumed["iterations"] == 2 and resumed["frames"] == 32
    twice = [train_rl(tmp_path / f"b{i}", 0, iterations=2, **kw) for i in range(2)]
    ra, rb = (read_curve(tmp_path / f"b{i}" / "curve.csv") for i in range(2))
    for key in ("frames", "episodes", "mean_return", "policy_loss", "approx_kl", "clip_fraction", "success_rate",
                "giver_grasped_rate"):
        assert [r[key] for r in ra] == [r[key] for r in rb], key  # same seed, same run
    assert twice[0]["final_mean_return"] == twice[1]["final_mean_return"]
    a, b = load_selector(tmp_path / "b0" / "model.pt"), load_selector(tmp_path / "b1" / "model.pt")
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    assert torch.load(tmp_path / "a" / "model.pt", weights_only=True)["format"] == FORMAT
    assert (tmp_path / "a" / "curve.png").is_file()
    with pytest.raises(ValueError, match="resumes a run of"):
        train_rl(tmp_path / "a", 0, iterations=3, **{**kw, "config": replace(cfg, frames_per_batch=32)})


def test_an_old_jointppo_model_is_refused_with_a_message_to_retrain(tmp_path):
    from wtfg.tasks.handover.rl import load_selector

    from wtfg.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "model.pt", {"task": "handover", "method": "rl", "spec": {"kind": "modulator"},
                                            "state_dict": {}})
    with pytest.raises(ValueError, match="retrain it with `wtfg train handover --method rl`"):
        load_selector(tmp_path / "model.pt")


def test_steepest_prior_makes_the_untrained_selector_choose_the_steepest_valid_path():
    from wtfg.tasks.handover.rl import GRADIENT_NORMS, greedy_choices

    torch.manual_seed(0)
    x = torch.randn(64, 2, FEATURES) * 0.1
    norms = 10.0 ** torch.empty(64, 2, 3).uniform_(-11, -4)
    x[..., GRADIENT_NORMS] = torch.as_tensor(scaled_log_norm(norms.numpy()), dtype=torch.float32)
    mask = torch.ones(64, 2, CHOICES, dtype=torch.bool)
    mask[::3, 0, 0] = False  # the first real path of the giver invalid on some steps
    model = joint_selector(1e3)
    greedy = greedy_choices(model, x.flatten(1), mask.flatten(1))
    # exhaustive reference: the largest gradient norm among the valid real paths
    best = norms.masked_fill(~mask[..., :3], -1.0).argmax(-1)
    assert torch.equal(greedy, best)
    plain = joint_selector(None)
    assert plain.log_beta is None and not torch.equal(greedy_choices(plain, x.flatten(1), mask.flatten(1)), best)
    with pytest.raises(ValueError, match="positive"):
        joint_selector(0.0)


def test_fit_joint_reproduces_a_rule_for_both_arms():
    from wtfg.tasks.handover.rl import fit_joint, greedy_choices

    torch.manual_seed(0)
    x = torch.randn(2000, 2, FEATURES)
    mask = torch.ones(2000, 2, CHOICES, dtype=torch.bool)
    mask[:, 1, 0] = False
    # the rule: the giver takes the sign pattern of two features, the receiver "stay" or candidate 1
    y = torch.stack([(x[:, 0, 0] > 0).long() * 2 + (x[:, 0, 1] > 0).long(),
                     torch.where(x[:, 1, 2] > 0, torch.tensor(STAY), torch.tensor(1))], dim=1)
    x, mask = x.flatten(1), mask.flatten(1)
    model = joint_selector(None)
    before = float((greedy_choices(model, x, mask) == y).float().mean())
    fit_joint(model, x[:1600], mask[:1600], y[:1600], epochs=60)
    after = float((greedy_choices(model, x[1600:], mask[1600:]) == y[1600:]).float().mean())
    assert after > 0.9 and after > before + 0.4, (before, after)


def test_training_from_the_ld_selector_records_the_fit_and_resumes(tmp_path):
    pytest.importorskip("robosuite")
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.rl import train_rl

    from wtfg.models import shipped_model

    cfg = replace(HANDOVER_PPO, frames_per_batch=12, minibatch=12, epochs=1, critic_warmup=1)
    kw = dict(config=cfg, envs=1, env_config=EnvConfig(horizon=6), init=shipped_model("handover", "ld"),
              distill_episodes=3)
    first = train_rl(tmp_path, 0, iterations=1, **kw)
    fitted = torch.load(tmp_path / "model.pt", weights_only=True)["state_dict"]
    assert first["distill_episodes"] == 3 and first["distill_steps"] == 3 * 6
    assert 0.0 <= first["held_out_agreement"] <= 1.0 and (tmp_path / "distill.json").is_file()
    resumed = train_rl(tmp_path, 0, iterations=2, **kw)  # reads distill.json, does not refit
    assert resumed["iterations"] == 2 and resumed["fit_loss"] == first["fit_loss"]
    assert fitted["action_net.weight"].abs().sum() > 0


def test_the_critic_warm_up_holds_the_actor(tmp_path):
    pytest.importorskip("robosuite")
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.rl import joint_selector, train_rl

    cfg = replace(HANDOVER_PPO, frames_per_batch=12, minibatch=12, epochs=1, critic_warmup=1)
    train_rl(tmp_path, 0, iterations=1, config=cfg, envs=1, env_config=EnvConfig(horizon=6))
    torch.manual_seed(0)  # train_rl seeds torch with the run's seed before it builds the selector
    start = joint_selector().state_dict()
    held = torch.load(tmp_path / "model.pt", weights_only=True)["state_dict"]
    actor = [k for k in start if k.startswith(("mlp_extractor.policy_net", "action_net", "log_beta"))]
    critic = [k for k in start if k.startswith(("mlp_extractor.value_net", "value_net"))]
    assert actor and critic
    assert all(torch.equal(held[k], start[k]) for k in actor)
    assert not all(torch.equal(held[k], start[k]) for k in critic)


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
