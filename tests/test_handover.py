"""The handover task in robosuite: kinematics, obstacles, the Gymnasium API, short end-to-end runs.

One environment is shared by the module (robosuite builds a model in seconds). Full episodes that
measure the expert's and steepest AICON's success rates are marked slow.
"""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest
import torch

pytest.importorskip("robosuite")
logging.getLogger("robosuite").setLevel(logging.ERROR)

from wtfg.factors.kinematics import PandaKinematics  # noqa: E402
from wtfg.tasks.handover.conditions import CONDITIONS, sample_scenario  # noqa: E402
from wtfg.tasks.handover.env import EnvConfig, HandoverEnv  # noqa: E402
from wtfg.tasks.handover.episodes import HandoverEpisodes  # noqa: E402
from wtfg.tasks.handover.layout import BASE_YAW, base_position  # noqa: E402
from wtfg.tasks.handover.obstacles import padded_aabbs  # noqa: E402
from wtfg.tasks.handover.task import TASK  # noqa: E402

from wtfg.episodes import play, record_demos, run_episodes  # noqa: E402

SHORT = HANDOVER_HORIZON = 30


@pytest.fixture(scope="module")
def env(handover_env):
    return handover_env


def _on(env):
    """The handover task with its episodes on the module's shared (short) environment."""
    return dataclasses.replace(TASK, episodes=lambda configs: HandoverEpisodes(configs, env=env))


def _chosen_candidates_are_valid(records) -> int:
    """Asserts that every chosen candidate is valid; returns the number of choices."""
    n = 0
    for r in records:
        for arm, cand in r.candidates.items():
            k = r.choice.get(arm)
            assert k is None or bool(cand.valid[k]), (r.step, arm, k)
            n += 1
    return n


def test_graph_kinematics_match_the_simulator_site_within_1e_6_m(env):
    sc = sample_scenario(np.random.default_rng(4), "robot_yaw", 1)
    assert sc.yaw_offsets != (0.0, 0.0)
    obs, _ = env.reset(options={"scenario": sc})
    kin = [PandaKinematics(base_position(i), BASE_YAW[i] + sc.yaw_offsets[i]) for i in range(2)]
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(15):
        obs, *_ = env.step(rng.uniform(-1, 1, 8))
        for i in range(2):
            p = kin[i].end_effector(torch.as_tensor(obs["joint_pos"][i])).numpy()
            worst = max(worst, float(np.abs(p - obs["ee_pos"][i]).max()))
    assert worst < 1e-6  # measured ≈ 2e-8 m
    assert float(kin[0].joint_limit_margin(torch.as_tensor(obs["joint_pos"][0]))) > 0


def test_obstacles_are_in_the_simulation_where_the_graph_thinks(env):
    sc = sample_scenario(np.random.default_rng(1), "in_distribution", 4)
    obs, _ = env.reset(options={"scenario": sc})
    s = env.suite
    assert len(s.box_geom_ids) == 4
    for box, gid in zip(sc.obstacles, s.box_geom_ids):
        assert np.allclose(s.sim.data.geom_xpos[gid], box.center, atol=1e-9)
        assert np.allclose(s.sim.model.geom_size[gid], box.half_size, atol=1e-9)
        assert np.allclose(s.sim.data.geom_xmat[gid].reshape(3, 3), np.eye(3), atol=1e-9)  # axis-aligned
    boxes, mask = padded_aabbs(list(sc.obstacles))
    assert np.array_equal(obs["obstacles"], boxes) and obs["obstacle_mask"].tolist() == [1, 1, 1, 1]
    # MuJoCo's own distance from the wall to a finger pad agrees with the analytic box distance of its nearest point.
    import mujoco

    wall, m, d = sc.obstacles[0], s.sim.model._model, s.sim.data._data
    pad = s.sim.model.geom_name2id(s.robots[0].gripper["right"].important_geoms["left_fingerpad"][0])
    fromto = np.zeros(6)
    dist = mujoco.mj_geomDistance(m, d, s.box_geom_ids[0], pad, 1.0, fromto)
    assert 0 < dist < 1.0
    assert dist == pytest.approx(float(wall.distance(fromto[3:][None])[0]), abs=1e-4)


def test_env_rejects_bad_input(env):
    with pytest.raises(ValueError, match="unknown handover condition"):
        HandoverEnv(EnvConfig(condition="moon"))
    with pytest.raises(ValueError, match="1..4"):
        HandoverEnv(EnvConfig(obstacles=5))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="8 components"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="not finite"):
        env.step(np.full(8, np.nan))
    assert set(CONDITIONS) >= {"robot_yaw", "wrench", "cylinder", "hollow_cylinder", "object_x", "obstacle_large"}


def test_reset_is_seeded_and_the_observation_fits_its_space(env):
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=7)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
        assert env.observation_space[k].contains(a[k]), k
    c, _ = env.reset(seed=8)
    assert not np.array_equal(a["object_pos"], c["object_pos"])


def test_short_aicon_run_end_to_end_is_reproducible_and_its_log_replays(env, tmp_path, monkeypatch):
    task, configs = _on(env), {"env": env.config}
    s1 = run_episodes(task, "aicon", configs, tmp_path / "a", episodes=1, seed=3)
    s2 = run_episodes(task, "aicon", configs, tmp_path / "b", episodes=1, seed=3, log=False, plot=False)
    saved = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert len(saved["episodes"]) == 1 and saved["episodes"][0]["steps"] == SHORT
    assert saved["episodes"][0]["scenario"]["object"] == "hammer"
    r1, r2 = s1["episodes"][0], s2["episodes"][0]
    for k in ("seed", "steps", "success", "giver_grasped", "receiver_distance", "choices", "scenario"):
        assert r1[k] == r2[k], k
    choices = r1["choices"]
    for arm in ("giver", "receiver"):
        assert sum(choices[arm][n] for n in ("null_1+", "null_1-", "null_2+", "null_2-")) == 0  # steepest real only
        assert sum(choices[arm].values()) == SHORT
    assert (tmp_path / "a" / "episode_000.png").stat().st_size > 10_000
    assert s1["outputs"]["plots"] == [str(tmp_path / "a" / "episode_000.png")]
    from wtfg.replay import replay_log
    from wtfg.runlog import RunLogReader

    log = s1["outputs"]["logs"][0]
    topics = set(RunLogReader(log).topics())
    assert {"/beliefs/object", "/paths/disp_g", "/sensors/ee_pos_g", "/sensors/obstacles"} <= topics
    # the policy's candidates and choices, one message per arm and policy call
    msgs = [r.message for r in RunLogReader(log).records(["/policy/giver"])]
    assert len(msgs) == SHORT and all(len(m["valid"]) == 7 and -1 <= m["choice"] < 7 for m in msgs)
    monkeypatch.setattr("wtfg.task.get_task", lambda name: TASK)  # the registry may list tasks not built here
    report = replay_log(log)  # the graph rebuilt from the log's metadata estimates what was logged
    assert report.steps == SHORT + 1 and report.max_mean_diff < 1e-9 and report.max_cov_diff < 1e-9
    with HandoverEpisodes(configs, env=env) as eps:
        ep = play(eps, "aicon", 3)
    assert ep.metrics == {k: float(r1[k]) for k in ("success", "steps", "giver_grasped", "receiver_distance")}
    assert _chosen_candidates_are_valid(ep.policy.records) == 2 * SHORT


def test_short_expert_demos_carry_soft_labels(env, tmp_path):
    record_demos(_on(env), {"env": env.config}, tmp_path, episodes=1, seed=0)
    s = json.loads((tmp_path / "demos.json").read_text())
    assert s["expert"] == TASK.demos.expert and set(s["fields"]) == set(TASK.demos.fields)
    demos = np.load(tmp_path / "demos.npz")
    assert set(demos.files) == set(TASK.demos.fields)
    n = len(demos["residual"])
    assert n >= SHORT  # both arms move in most steps
    assert demos["directions"].shape == (n, 7, 3) and demos["label"].shape == (n, 7)
    assert np.all(demos["weights"][~demos["valid"]] == 0)  # masked candidates get no weight
    assert np.allclose(demos["label"].sum(1)[demos["weights"].sum(1) > 0], 1.0)
    recon = np.einsum("nk,nkd->nd", demos["weights"], demos["directions"])
    unit = demos["command"] / np.linalg.norm(demos["command"], axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(recon - unit, axis=1), demos["residual"], atol=1e-9)
    assert np.median(demos["residual"]) < 0.05
    assert s["labelled_rows"] == s["rows"] == n and s["label_residual_median"] == pytest.approx(
        float(np.median(demos["residual"])))


def test_the_task_declaration_imports_no_simulator():
    import subprocess
    import sys

    code = ("import sys; import wtfg.tasks.handover.task as t; "
            "print(sorted(m for m in ('robosuite', 'mujoco', 'gymnasium') if m in sys.modules), t.TASK.name)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["[]", "handover"]


def test_the_task_declares_the_evaluation_s_methods_sweeps_and_conditions():
    from wtfg.tasks.handover.config import EnvConfig as LightConfig

    from wtfg.end_to_end import KINDS

    assert EnvConfig is LightConfig  # env.py re-exports the light config
    assert TASK.end_to_end == KINDS and TASK.policies == ("aicon", "expert", "ld", "rl")
    assert TASK.learned == ("ld", "rl") and TASK.metric == "success"
    assert set(TASK.methods) == set(TASK.policies) | set(KINDS)  # every baseline's model is shipped
    assert TASK.configs_for("obstacles", 3)["env"] == EnvConfig(obstacles=3)
    assert TASK.configs_for("ood", "wrench")["env"] == EnvConfig(condition="wrench")
    assert {sw.condition: len(sw.values) for sw in TASK.sweeps} == {"obstacles": 4, "ood": len(CONDITIONS) - 1}
    with HandoverEpisodes(TASK.default_configs()) as eps:
        assert eps.horizon == EnvConfig().horizon + 1
        with pytest.raises(ValueError, match="no-such-policy"):
            eps.policy("no-such-policy")
        assert eps._env is None  # nothing built yet: the simulator starts at the first episode


@pytest.mark.slow
def test_expert_succeeds_and_steepest_aicon_mostly_fails_in_distribution(tmp_path):
    # Measured (seeds 0-9): expert 10/10 in 142 steps on average; steepest AICON 0/10, the giver grasping in all
    # ten and then pressing the object against the wall while the receiver chatters between reach and avoid.
    expert = run_episodes(TASK, "expert", None, tmp_path / "e", episodes=10, seed=0, log=False, plot=False)
    assert expert["aggregate"]["success"]["mean"] >= 0.8
    aicon = run_episodes(TASK, "aicon", None, tmp_path / "a", episodes=6, seed=0, log=False, plot=False)
    assert aicon["aggregate"]["success"]["mean"] <= 0.34
    assert aicon["aggregate"]["giver_grasped"]["mean"] >= 0.5  # it does pick the object up, then stalls at the wall


@pytest.mark.slow
@pytest.mark.parametrize("condition", CONDITIONS)
def test_expert_handles_every_condition(condition, tmp_path):
    s = run_episodes(TASK, "expert", {"env": EnvConfig(condition=condition)}, tmp_path, episodes=2, seed=0,
                     log=False, plot=False)
    assert s["aggregate"]["success"]["mean"] >= 0.5


@pytest.mark.slow
def test_expert_with_four_obstacles(tmp_path):
    s = run_episodes(TASK, "expert", {"env": EnvConfig(obstacles=4)}, tmp_path, episodes=2, seed=0, log=False,
                     plot=False)
    assert s["aggregate"]["success"]["mean"] >= 0.5


@pytest.mark.slow
def test_offscreen_snapshots_survive_hard_resets():
    import os
    import subprocess
    import sys

    from wtfg.tasks.handover.env import offscreen_available

    if not offscreen_available():
        pytest.skip("no EGL/OSMesa off-screen OpenGL on this machine")
    code = (
        "import numpy as np\n"
        "from wtfg.tasks.handover.env import EnvConfig, HandoverEnv\n"
        "env = HandoverEnv(EnvConfig(render_offscreen=True))\n"
        "imgs = []\n"
        "for seed in (5, 6, 5):\n"
        "    env.reset(seed=seed)\n"
        "    imgs.append(env.render().astype(int))\n"
        "env.close()\n"
        "print(int(np.abs(imgs[0] - imgs[2]).max()), int(np.abs(imgs[0] - imgs[1]).mean() > 0.1), "
        "float((imgs[2] > 200).all(-1).mean()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, MUJOCO_GL="egl"), capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    same, differ, white = out.stdout.split()[-3:]
    assert int(same) == 0 and int(differ) == 1  # the same scenario renders the same picture after two rebuilds
    assert float(white) > 0.1  # the white table fills a good part of the front view (noise: ≈ 1 %, black: 0)


def test_ld_selector_trains_on_labelled_rows_and_runs_as_a_policy(env, tmp_path):
    from wtfg.tasks.handover.learned import train_ld
    from wtfg.tasks.handover.training import collect

    rows, _ = collect(range(2), env=env)
    np.savez(tmp_path / "rows.npz", **rows)
    rec = train_ld(tmp_path, tmp_path / "ld", epochs=50)
    assert rec["samples"] >= SHORT and rec["episodes"] == 2
    checkpoint = str(tmp_path / "ld" / "model.pt")
    s = run_episodes(_on(env), "ld", {"env": env.config}, tmp_path / "run", episodes=1, seed=5, plot=False,
                     checkpoint=checkpoint)
    assert s["episodes"][0]["steps"] == SHORT and s["options"]["run"]["checkpoint"] == checkpoint
    with HandoverEpisodes({"env": env.config}, env=env) as eps:
        ep = play(eps, eps.policy("ld", checkpoint), 5)
    assert ep.metrics["steps"] == SHORT
    _chosen_candidates_are_valid(ep.policy.records)  # masked never chosen
