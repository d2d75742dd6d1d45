"""The task factor on the pressure plate: its view of the graph, the training env, a trained model as a policy."""

from __future__ import annotations

import pytest
import torch
from wtfg.tasks.pressure_plate.env import PressurePlateConfig
from wtfg.tasks.pressure_plate.modulated import PressurePlateModulatorEnv, modulator

from wtfg.checkpoint import save_checkpoint
from wtfg.modulator import Decision


@pytest.mark.slow
def test_following_the_oracle_through_the_modulator_env_solves_the_puzzle():
    env = PressurePlateModulatorEnv(robots=(2,))
    inp = env.reset(4)
    assert inp.paths.shape[:3] == (1, 2, 4) and sorted(inp.robots[0, :, 0].tolist()) == [0.25, 0.75]
    done, info = False, {}
    while not done:
        label = env.expert()
        n = len(label)
        d = Decision(action=torch.zeros(1, n, 2), log_prob=torch.zeros(1, n), entropy=torch.zeros(1, n),
                     selection=label.view(1, n), gain=torch.full((1, n), 20.0))
        inp, reward, terminated, truncated, info = env.step(d)
        done = terminated or truncated
        assert reward.shape == (n,) and bool((reward == reward[0]).all())  # the team reward for every robot
    assert info["stage"] == 3, info


def _episodes(env: PressurePlateConfig):
    from wtfg.tasks.pressure_plate.config import GraphConfig, PolicyConfig
    from wtfg.tasks.pressure_plate.episodes import PressurePlateEpisodes

    return PressurePlateEpisodes({"env": env, "graph": GraphConfig(), "policy": PolicyConfig()})


def test_a_trained_model_runs_as_a_pressure_plate_policy(tmp_path):
    from wtfg.episodes import play

    torch.manual_seed(0)
    state = {"task": "pressure-plate", "method": "ld", "spec": {"kind": "modulator"},
             "state_dict": modulator().state_dict()}
    path = save_checkpoint(tmp_path / "model.pt", state)
    with _episodes(PressurePlateConfig(robots=3, max_steps=30)) as eps:
        ep = play(eps, eps.policy("ld", path), 1)
    assert ep.metrics["steps"] == 30 and any(c is not None for step in ep.trace.choices for c in step)
    with pytest.raises(ValueError, match="no trained 'rl' model|not a pressure-plate"):
        _episodes(PressurePlateConfig(robots=2, max_steps=5)).policy("rl", tmp_path / "missing.pt")


def _rule_from_team_features(row) -> int:
    """The E.3 rule written on one robot's team features only (no other robot's row)."""
    from wtfg.tasks.pressure_plate.graph import DOOR, GOAL, PLATE_LEFT, PLATE_RIGHT
    from wtfg.tasks.pressure_plate.modulated import TEAM_FEATURES

    f = dict(zip(TEAM_FEATURES, row))
    if not f["left_room"]:
        return PLATE_RIGHT if f["teammates_left"] > 0 and f["nearest_right"] else GOAL
    if f["nearest_left"] and not f["teammate_pressing"]:
        return PLATE_LEFT
    return DOOR


def test_the_team_features_carry_what_the_oracle_rule_reads():
    # The oracle's rule compares robots (nearest to a plate in its room, held open by another);
    # each robot's team-feature row must decide its label on its own, on random states.
    import numpy as np
    from wtfg.tasks.pressure_plate.expert import assign
    from wtfg.tasks.pressure_plate.modulated import team_features

    rng = np.random.default_rng(0)
    pl, pr, radius = np.array([-1.0, 0.5]), np.array([1.2, -0.4]), 0.15
    checked = 0
    for _ in range(400):
        n = int(rng.integers(2, 7))
        pos = rng.uniform(-1.8, 1.8, (n, 2))
        presses = rng.random(n) < 0.3  # put some robots on a plate
        for i in np.flatnonzero(presses):
            pos[i] = (pl if pos[i, 0] <= 0 else pr) + rng.normal(0, 0.05, 2)
        on = (np.linalg.norm(pos - pl, axis=1) <= radius) | (np.linalg.norm(pos - pr, axis=1) <= radius)
        labels = assign(pos, pl, pr, on)
        rows = team_features(pos, pl, pr, radius)
        assert rows.shape == (n, 8)
        assert [_rule_from_team_features(r) for r in rows] == labels.tolist()
        checked += n
    assert checked > 1000


def test_the_modulator_sees_the_team_features():
    from wtfg.tasks.pressure_plate.modulated import ROBOT_FEATURES, TEAM_FEATURES, team_features

    env = PressurePlateModulatorEnv(robots=(3,))
    inp = env.reset(2)
    assert inp.robots.shape == (1, 3, ROBOT_FEATURES) and ROBOT_FEATURES == 5 + len(TEAM_FEATURES)
    pos, pl, pr, _ = env.oracle.state(env.result)
    want = team_features(pos, pl, pr, env.config.plate_radius)
    assert torch.allclose(inp.robots[0, :, 5:], torch.tensor(want, dtype=torch.float32))


def test_the_direct_env_flattens_every_robot_and_pays_the_team_reward():
    import numpy as np
    from wtfg.tasks.pressure_plate.env import QUADROTOR, PressurePlateEnv
    from wtfg.tasks.pressure_plate.training import TRAINING, PressurePlateDirectEnv

    config = PressurePlateConfig(max_steps=25)
    direct = PressurePlateDirectEnv(robots=(3,), env=config)
    assert TRAINING.direct_dims == (direct.observation_size, direct.action_size) == (6 * 33 + 4 + 12 + 5 + 100, 14)
    reference = PressurePlateEnv(PressurePlateConfig(robots=3, max_steps=25))
    obs, _ = direct.reset(seed=7)
    ref, _ = reference.reset(seed=7)
    assert obs.shape == (direct.observation_size,) and obs.dtype == np.float32
    for i in range(3):
        assert np.array_equal(obs[33 * i:33 * i + 32], ref[f"robot_{i}"]) and obs[33 * i + 32] == 1.0
    assert not obs[99:198].any()  # empty slots
    q = ref[QUADROTOR]
    assert np.array_equal(obs[198:208], q[:10]) and not obs[208:214].any() and np.array_equal(obs[214:], q[10:])
    rng = np.random.default_rng(0)
    total, done, info = 0.0, False, {}
    while not done:
        a = rng.uniform(-1.2, 1.2, 14)
        obs, r, term, trunc, info = direct.step(a)
        c = np.clip(a, -1, 1)
        actions = {QUADROTOR: c[:2] * config.drone_speed}
        actions.update({f"robot_{i}": c[2 + 2 * i:4 + 2 * i] * config.ground_speed for i in range(3)})
        ref, rewards, terms, truncs, _ = reference.step(actions)
        assert r == rewards[QUADROTOR] == rewards["robot_0"]
        assert (term, trunc) == (terms[QUADROTOR], truncs[QUADROTOR])
        total += r
        done = term or trunc
    assert info["steps"] == 25 and info["return"] == pytest.approx(total) and 0.0 <= info["stage_fraction"] <= 1.0
    with pytest.raises(ValueError, match="14 finite numbers"):
        direct.step(np.zeros(4))
    with pytest.raises(ValueError, match="raise max_robots"):
        PressurePlateDirectEnv(robots=(7,))


@pytest.mark.slow
def test_dagger_fits_the_oracle_on_its_own_states(tmp_path):
    from wtfg.tasks.pressure_plate.modulated import WARMUP
    from wtfg.tasks.pressure_plate.training import train_ld

    from wtfg.dagger import DaggerConfig
    from wtfg.models import load_policy

    record = train_ld(tmp_path, 0, config=DaggerConfig(rounds=2, episodes=1, epochs=5),
                      env=PressurePlateConfig(max_steps=40), robots=(2,))
    assert record["frames"] == 2 * (40 - WARMUP) and record["episodes"] == 2 and record["labelled_robot_steps"] > 0
    rows = (tmp_path / "curve.csv").read_text().splitlines()
    assert rows[0].startswith("round,frames,episodes,beta,agreement") and len(rows) == 3
    assert "mean_stage_fraction" in rows[0] and "mean_success" in rows[0]
    policy = load_policy(modulator, "pressure-plate", "ld", tmp_path / "model.pt")
    assert sum(p.numel() for p in policy.parameters()) > 0


SHIPPED = ("ld", "rl")
SHIPPED_BASELINES = ("mlp", "rnn", "mamba", "transformer")


@pytest.mark.parametrize("method", SHIPPED)
def test_the_shipped_task_factor_loads_and_runs(method):
    from wtfg.episodes import play
    from wtfg.models import shipped_model

    assert shipped_model("pressure-plate", method).is_file()
    with _episodes(PressurePlateConfig(robots=3, max_steps=15)) as eps:
        ep = play(eps, method, 3)
    assert ep.metrics["steps"] == 15 and any(c is not None for step in ep.trace.choices for c in step)


@pytest.mark.parametrize("method", SHIPPED_BASELINES)
def test_the_shipped_end_to_end_baseline_loads_and_runs(method):
    from wtfg.tasks.pressure_plate.training import PressurePlateDirectEnv

    from wtfg.learning import run_direct_episode

    for n in (3, 6):  # the training sizes' neighbour and the largest of the sweep
        info = run_direct_episode("pressure-plate", method, 1,
                                  env=PressurePlateDirectEnv(robots=(n,), env=PressurePlateConfig(max_steps=20)))
        assert info["steps"] == 20 and 0.0 <= info["stage_fraction"] <= 1.0


def test_the_imitation_loss_is_the_selectors_cross_entropy_plus_the_gain_offset():
    from wtfg.tasks.pressure_plate.modulated import CONTEXT_FEATURES, PATH_FEATURES, ROBOT_FEATURES

    from wtfg.dagger import imitation_loss as selection_loss
    from wtfg.modulator import ModulatorInput

    torch.manual_seed(0)
    B, N, P = 5, 3, 4
    inp = ModulatorInput(torch.randn(B, N, ROBOT_FEATURES), torch.randn(B, CONTEXT_FEATURES),
                         torch.randn(B, N, P, PATH_FEATURES), torch.ones(B, N, dtype=torch.bool),
                         torch.rand(B, N, P) > 0.2)
    inp.path_mask[:, :, 2] = True
    labels = torch.full((B, N), 2)
    valid = torch.rand(B, N) > 0.3
    policy = modulator()
    with torch.no_grad():
        h, e = policy.embed(inp)
        select, gain = policy.head.distributions(h, e, inp.path_mask, inp.paths)
        m = valid.float()
        ce = -(select.log_prob(labels) * m).sum() / m.sum()
        offset = ((gain.mean / 20.0) ** 2 * m).sum() / m.sum()
        loss, hits = selection_loss(policy, inp, labels, valid)
    assert loss.item() == pytest.approx((ce + offset).item(), rel=1e-5) and offset.item() > 0
    assert torch.equal(hits, (select.probs.argmax(-1) == 2) & valid)
