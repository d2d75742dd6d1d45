"""Pressure-plate policies, KNN, metrics and the command line (run, demos, replay); slow: the success rates."""

from __future__ import annotations

import json

import numpy as np
import pytest
from wtfg.tasks.pressure_plate.demos import fit_knn, load_demos, record_demos
from wtfg.tasks.pressure_plate.env import PressurePlateConfig
from wtfg.tasks.pressure_plate.experiment import build, run_episode
from wtfg.tasks.pressure_plate.graph import GraphConfig
from wtfg.tasks.pressure_plate.knn import FEATURES, KnnClassifier, robot_features
from wtfg.tasks.pressure_plate.metrics import aggregate, episode_metrics
from wtfg.tasks.pressure_plate.policies import make_policy

from wtfg.cli import main
from wtfg.runlog import RunLogReader


def test_knn_matches_a_brute_force_vote():
    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(200, 5)), rng.integers(0, 4, 200)
    Q = rng.normal(size=(30, 5))
    knn = KnnClassifier(7).fit(X, y)
    Xs, Qs = (X - X.mean(0)) / (X.std(0) + 1e-9), (Q - X.mean(0)) / (X.std(0) + 1e-9)
    for q, got in zip(Qs, knn.predict(Q)):
        order = sorted(range(len(Xs)), key=lambda j: (float(((Xs[j] - q) ** 2).sum()), j))[:7]
        votes = {c: sum(y[j] == c for j in order) for c in set(y[order])}
        best = max(votes.values())
        expected = next(y[j] for j in order if votes[y[j]] == best)
        assert got == expected
    assert (KnnClassifier(1).fit(X, y).predict(X) == y).all()  # k = 1 recalls its training set


def test_knn_errors_are_named():
    with pytest.raises(ValueError, match="k must be"):
        KnnClassifier(0)
    with pytest.raises(RuntimeError, match="fit"):
        KnnClassifier().predict(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="NaN"):
        KnnClassifier().fit(np.array([[np.nan, 0.0]]), [0])
    with pytest.raises(ValueError, match="queries"):
        KnnClassifier().fit(np.zeros((3, 2)), [0, 1, 0]).predict(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="fitted KnnClassifier"):
        make_policy("knn", build(PressurePlateConfig(robots=2), GraphConfig())[1], PressurePlateConfig(robots=2))
    with pytest.raises(ValueError, match="unknown pressure-plate policy"):
        make_policy("greedy", None, PressurePlateConfig())


def test_same_seed_same_episode_through_the_graph_and_the_policy():
    env = PressurePlateConfig(robots=2, max_steps=8)
    a, b = run_episode("expert", 3, env), run_episode("expert", 3, env)
    c = run_episode("expert", 4, env)
    assert np.array_equal(a.robots, b.robots) and a.choices == b.choices and a.metrics == b.metrics
    assert not np.array_equal(a.robots, c.robots)


def test_features_keep_their_width_for_any_team_size():
    for n in (2, 5):
        env = PressurePlateConfig(robots=n, max_steps=3)
        built = build(env, GraphConfig())
        tr = run_episode("aicon", 0, env, built=built, keep=True)
        f = robot_features(tr.results[-1], built[1])
        assert f.shape == (n, len(FEATURES)) and np.isfinite(f).all()
        assert set(np.round(f[:, FEATURES.index("teammates_left")] * (n - 1))) <= set(range(n))


def test_metrics_and_aggregate():
    m = episode_metrics(3, 2, (10, 50, -1), False, 300, -2.0)
    assert m.stage_fraction == pytest.approx(2 / 3) and not m.success
    a = aggregate([m, episode_metrics(3, 3, (10, 50, 90), True, 90, 60.0)])
    assert a["stage_fraction"]["mean"] == pytest.approx((2 / 3 + 1) / 2) and a["success_rate"] == 0.5
    assert a["stage_counts"] == [0, 0, 1, 1]
    # a success the stage machine did not follow (everyone let across by a right-plate holder) completes all 3
    assert episode_metrics(3, 0, (-1, -1, -1), True, 61, 57.0).stage_fraction == 1.0
    with pytest.raises(ValueError, match="stage"):
        episode_metrics(3, 4, (), False, 1, 0.0)


def test_wtfg_run_and_demos_pressure_plate_write_their_outputs(tmp_path, capsys):
    demos = tmp_path / "demos"
    assert main(["demos", "pressure-plate", "--episodes", "1", "--robots", "2", "--max-steps", "8",
                 "--seed", "9", "--out", str(demos), "--quiet"]) == 0
    arrays = load_demos(demos / "demos.npz")
    meta = json.loads((demos / "demos.json").read_text())
    assert meta["rows"] == len(arrays["label"]) == 2 * 9  # 9 steps (the last one observed) x 2 robots
    assert arrays["features"].shape == (18, len(FEATURES)) and arrays["gradients"].shape == (18, 4, 2)
    assert set(arrays["robot"]) == {0, 1} and (arrays["path"] >= 0).all()
    out = tmp_path / "run"
    rc = main(["run", "pressure-plate", "--policy", "knn", "--demos", str(demos / "demos.npz"), "--robots", "2",
               "--episodes", "2", "--max-steps", "6", "--seed", "4", "--out", str(out), "--quiet"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["policy"] == "knn" and [e["seed"] for e in s["episodes"]] == [4, 5]
    fr = [e["stage_fraction"] for e in s["episodes"]]
    assert s["aggregate"]["stage_fraction"]["mean"] == pytest.approx(np.mean(fr))
    assert (out / "episode.png").stat().st_size > 10_000
    logs = sorted(out.glob("*.mcap"))
    assert len(logs) == 2
    reader = RunLogReader(logs[0])
    assert reader.metadata["policy"] == "knn" and reader.metadata["task"] == "pressure-plate"
    assert "/paths/robot_1_velocity" in reader.topics() and "/beliefs/robot_0_plate_left" in reader.topics()
    assert "mean stage fraction" in capsys.readouterr().out
    assert main(["replay", str(logs[0]), "--quiet"]) == 0  # the log names its graph: estimation replays
    assert "identical" in capsys.readouterr().out


@pytest.mark.parametrize("argv, what", [
    (["--robots", "0"], "--robots must be >= 1"), (["--episodes", "0"], "--episodes must be >= 1"),
    (["--door-width", "0.1"], "too narrow"), (["--demos", "/nonexistent/demos.npz", "--policy", "knn"], "no such"),
    (["--knn-k", "0"], "--knn-k"),
])
def test_wtfg_run_pressure_plate_rejects_impossible_options(tmp_path, capsys, argv, what):
    assert main(["run", "pressure-plate", "--out", str(tmp_path), "--quiet", *argv]) == 2
    assert what in capsys.readouterr().err


def test_unknown_policy_is_an_argparse_error(tmp_path):
    with pytest.raises(SystemExit):
        main(["run", "pressure-plate", "--policy", "greedy", "--out", str(tmp_path)])


# -- slow: whole episodes ---------------------------------------------------------------------


@pytest.mark.slow
def test_expert_completes_most_episodes_aicon_mostly_not_knn_recorded():
    """N = 3, 8 seeded episodes each (about 4 minutes on the shared 2-core machine)."""
    env = PressurePlateConfig(robots=3)
    built = build(env, GraphConfig())
    rates = {}
    for policy in ("expert", "aicon"):
        ms = [run_episode(policy, s, env, built=built).metrics for s in range(8)]
        rates[policy] = (np.mean([m.success for m in ms]), np.mean([m.stage_fraction for m in ms]))
    knn = fit_knn(record_demos(3, 10**6, env, built=built), 5)
    ms = [run_episode("knn", s, env, built=built, classifier=knn).metrics for s in range(8)]
    rates["knn"] = (np.mean([m.success for m in ms]), np.mean([m.stage_fraction for m in ms]))
    print(rates)
    # measured over 5 seed blocks x 20 episodes: expert 100/100 successes, AICON 0/100, KNN 3/100 (stage fraction 0.13)
    assert rates["expert"][0] >= 0.75
    assert rates["aicon"][0] <= 0.25 and rates["aicon"][1] < rates["expert"][1]
    assert rates["knn"][1] <= rates["expert"][1] + 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("robots", [2, 4, 6])
def test_the_expert_solves_the_puzzle_for_other_team_sizes(robots):
    tr = run_episode("expert", 1, PressurePlateConfig(robots=robots, max_steps=500))
    assert tr.metrics.success and tr.metrics.stage == 3
    assert list(tr.metrics.stage_steps) == sorted(tr.metrics.stage_steps)


def test_an_obstacle_episode_runs_and_keeps_the_robots_out_of_the_obstacles():
    env = PressurePlateConfig(robots=2, obstacles=2, max_steps=12)
    tr = run_episode("expert", 0, env)
    obstacles = np.asarray(tr.truth["obstacles"])
    assert obstacles.shape == (2, 2) and tr.metrics.steps == 12
    d = np.linalg.norm(tr.robots[:, :, None, :] - obstacles[None, None], axis=-1)
    assert d.min() >= env.obstacle_radius + env.ground_radius - 0.01  # pymunk's contacts keep them apart
