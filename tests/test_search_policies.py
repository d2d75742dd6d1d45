"""Search policies, the TSP solver and expert, the metric and `wtfg run search` end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from wtfg.tasks.search.env import SearchConfig
from wtfg.tasks.search.metrics import episode_metrics, task_efficiency
from wtfg.tasks.search.policies import TspExpert
from wtfg.tasks.search.task import TASK
from wtfg.tasks.search.tsp import enumerate_open_paths, path_length, shortest_open_path

from wtfg.cli import main
from wtfg.episodes import run_episodes
from wtfg.runlog import RunLogReader


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small per-step tensors: a second thread only contends on the shared 2-core machine (DESIGN.md)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 6, 7])
def test_held_karp_is_optimal_against_exhaustive_enumeration(k):
    rng = np.random.default_rng(k)
    for _ in range(8):
        pts, start = rng.uniform(-1, 1, (k, 2)), rng.uniform(-1, 1, 2)
        order, length = shortest_open_path(start, pts)
        best_order, best = enumerate_open_paths(start, pts)
        assert sorted(order) == list(range(k))
        assert length == pytest.approx(best, abs=1e-12)
        assert path_length(start, pts, order) == pytest.approx(length, abs=1e-12)
        assert path_length(start, pts, best_order) == pytest.approx(best, abs=1e-12)


def test_tsp_on_a_line_and_degenerate_inputs():
    order, length = shortest_open_path([0, 0], [[3, 0], [1, 0], [2, 0]])
    assert order == (1, 2, 0) and length == pytest.approx(3.0)
    assert shortest_open_path([0, 0], np.zeros((0, 2))) == ((), 0.0)
    with pytest.raises(ValueError, match="too many"):
        shortest_open_path([0, 0], np.zeros((17, 2)))


def test_tsp_optimum_follows_the_optimal_tour_and_collects_in_its_order(search_episode):
    env = SearchConfig(targets=4, max_steps=400)
    tr = search_episode("tsp-optimum", 3, env)
    first = tr.frames[0].ground_truth
    order, _ = enumerate_open_paths(first["ground_robot"], first["targets"])
    at = np.array(tr.metrics.collected_at)
    assert (at >= 0).all()
    assert tuple(np.argsort(at)) == order
    # it drives the tour at full speed: the episode lasts the tour length over the speed, give or take contact
    length = path_length(first["ground_robot"], first["targets"], order) - 4 * env.collect_distance
    assert tr.metrics.all_found_at == pytest.approx(length / (env.ground_speed * env.dt), rel=0.1)


def test_seen_oracle_chooses_only_seen_targets_in_the_optimal_order(search_episode):
    env = SearchConfig(targets=4, max_steps=400)
    tr = search_episode("seen-oracle", 3, env)
    first = tr.frames[0].ground_truth
    order, _ = enumerate_open_paths(first["ground_robot"], first["targets"])
    from wtfg.tasks.search.graph import build_search_graph

    names = build_search_graph(env)[1]
    chose = 0
    for frame, result, choice in list(zip(tr.frames, tr.results, tr.choices))[:-1]:  # the last: episode over
        seen = [i for i in order if frame.ground_truth["collected"][i] < 0.5 and result.goal_available[names.goals[i]]]
        assert choice == (names.goals[seen[0]] if seen else None)
        chose += choice is not None
    assert chose > 10 and (np.array(tr.metrics.collected_at) >= 0).all()


def test_expert_labels_the_first_target_of_the_shortest_path_over_the_discovered_ones(search_episode):
    tr = search_episode("tsp-planner", 1, SearchConfig(targets=4, max_steps=120))
    from wtfg.tasks.search.graph import build_search_graph

    names = build_search_graph(SearchConfig(targets=4))[1]
    expert = TspExpert(names)
    labelled = 0
    for result, choice in zip(tr.results, tr.choices):
        live = [g for g in names.goals if result.goal_available[g]]
        label = expert.label(result)
        assert label[names.drone_action] == names.map_goal
        if not live:
            assert label[names.ground_action] is None
            continue
        assert label[names.ground_action] == choice  # the planner follows the expert
        idx = expert.path_labels(result)[names.ground_action]
        assert result.paths.for_action(names.ground_action).paths[idx].goal == choice
        if set(live) != set(expert._set or ()):
            continue
        rel = np.array([result.beliefs[names.relatives[names.goals.index(g)]].mean.numpy() for g in live])
        if len(live) == len(expert._plan):  # a fresh plan: its first target is the enumerated optimum's
            order, _ = enumerate_open_paths(np.zeros(2), rel)
            assert live[order[0]] == expert._plan[0]
            labelled += 1
    assert labelled > 0


def test_task_efficiency_and_metrics():
    assert task_efficiency([10, 40, 20], 400) == pytest.approx(0.9)
    assert task_efficiency([10, -1, 20], 400) == 0.0
    m = episode_metrics([5, 100], 100, 400, 119.0)
    assert (m.found, m.all_found_at, m.efficiency) == (2, 100, 0.75)
    m = episode_metrics([5, -1], 400, 400, -30.0)
    assert (m.found, m.all_found_at, m.efficiency) == (1, None, 0.0)
    with pytest.raises(ValueError):
        task_efficiency([1], 0)


def test_wtfg_run_search_writes_summary_logs_and_plot(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "search", "--policy", "max-grad", "--episodes", "2", "--targets", "2", "--max-steps", "60",
               "--seed", "4", "--out", str(out), "--quiet"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["policy"] == "max-grad" and s["options"]["env"]["targets"] == 2 and s["options"]["run"]["seed"] == 4
    assert s["metric"] == "efficiency"
    assert [e["seed"] for e in s["episodes"]] == [4, 5]
    effs = [e["efficiency"] for e in s["episodes"]]
    assert s["aggregate"]["efficiency"]["mean"] == pytest.approx(np.mean(effs))
    assert s["aggregate"]["efficiency"]["std"] == pytest.approx(np.std(effs))
    assert (out / "episode.png").stat().st_size > 10_000
    logs = sorted(out.glob("*.mcap"))
    assert len(logs) == 2
    reader = RunLogReader(logs[0])
    assert reader.metadata["policy"] == "max-grad" and reader.metadata["seed"] == "4"
    assert "/paths/ground_velocity" in reader.topics() and "/beliefs/rel_target_0" in reader.topics()
    steps = {r.step for r in reader.records(["/goals/minimise_map_uncertainty"])}
    assert len(steps) == s["episodes"][0]["steps"] + 1
    assert "efficiency" in capsys.readouterr().out
    assert main(["replay", str(logs[0]), "--quiet"]) == 0  # the log names its graph: estimation replays exactly
    assert "identical" in capsys.readouterr().out


@pytest.mark.parametrize("argv,what", [
    (["--targets", "0"], "--targets must be >= 1"), (["--targets", "300"], "do not fit"),
    (["--obstacles", "-2"], "--obstacles must be >= 0"), (["--episodes", "0"], "--episodes must be at least 1"),
])
def test_wtfg_run_search_rejects_impossible_options(tmp_path, capsys, argv, what):
    assert main(["run", "search", "--out", str(tmp_path), "--quiet", *argv]) == 2
    assert what in capsys.readouterr().err


def test_unknown_policy_is_an_error(tmp_path):
    with pytest.raises(SystemExit):
        main(["run", "search", "--policy", "greedy", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="has no policy 'greedy'"):
        run_episodes(TASK, "greedy", episodes=1)


def test_obstacle_episode_runs_and_keeps_the_robot_out_of_obstacles(search_episode):
    env = SearchConfig(targets=3, obstacles=3, max_steps=200)
    tr = search_episode("max-grad", 0, env)
    d = np.linalg.norm(tr.ground[:, None] - tr.obstacles[None], axis=2)
    assert d.min() >= env.ground_radius + env.obstacle_radius - 0.02  # pymunk contacts, a little slop
    assert tr.metrics.found >= 2


@pytest.mark.slow
def test_twenty_episodes_informed_methods_near_the_optimum():
    """20 seeded episodes with 5 targets (the issue's comparison; `wtfg run search --policy P --episodes 20
    --seed 100 --targets 5`). Seen on 2026-12-16, with every quadrotor exploring by AICON's law (mean ± std of
    the task efficiency, all found in): tsp-optimum 0.781 ± 0.043 (20/20), aicon 0.702 ± 0.094 (20/20),
    tsp-planner 0.701 ± 0.089 (20/20), max-grad 0.686 ± 0.108 (20/20): the informed methods cluster 0.08-0.10
    below the optimum, as in the paper."""
    env = SearchConfig(targets=5)
    configs = {**TASK.default_configs(), "env": env}
    res = {p: run_episodes(TASK, p, configs, episodes=20, seed=100)["aggregate"]
           for p in ("tsp-optimum", "max-grad", "tsp-planner", "aicon")}
    eff = {p: r["efficiency"]["mean"] for p, r in res.items()}
    assert res["tsp-optimum"]["all_found"]["mean"] >= 0.95
    assert res["max-grad"]["all_found"]["mean"] >= 0.9
    assert eff["tsp-optimum"] >= max(eff["max-grad"], eff["tsp-planner"], eff["aicon"])
    for p in ("max-grad", "tsp-planner"):
        assert eff[p] >= 0.75 * eff["tsp-optimum"]


def test_wtfg_demos_search_records_the_experts_labels(tmp_path, search_episode):
    out = tmp_path / "demos"
    assert main(["demos", "search", "--episodes", "1", "--targets", "3", "--max-steps", "50", "--seed", "2",
                 "--out", str(out), "--quiet"]) == 0
    a = np.load(out / "demos.npz")
    meta = json.loads((out / "demos.json").read_text())
    n = meta["rows"]
    assert set(meta["fields"]) == set(a.files)
    assert a["gradients"].shape == (n, 3, 2) and a["occupancy"].shape == (n, 100)
    lab, avail = a["ground_label"], a["available"]
    has = lab >= 0
    assert has.any()
    assert np.all(avail[has, lab[has]])  # the expert only assigns available goals
    assert np.all(~avail[~has].any(axis=1))  # and assigns one whenever some goal is available
    assert np.all(a["gradients"][~avail] == 0)
    tr = search_episode("tsp-planner", 2, SearchConfig(targets=3, max_steps=50))
    goals = [f"reach_target_{i}" for i in range(3)]
    assert [goals[i] if i >= 0 else None for i in lab] == tr.choices


def test_search_runs_under_the_evaluation_protocol(tmp_path):
    import dataclasses

    from wtfg.evaluation import evaluate

    small = dataclasses.replace(TASK, sweeps=(dataclasses.replace(TASK.sweeps[0], values=(2,)),))
    rows = evaluate(small, ["tsp-optimum"], seeds=1, episodes=1, out=tmp_path, backend="serial")
    assert {r["condition"] for r in rows} == {"in_distribution", "targets"}
    assert all(0 < float(r["efficiency"]) < 1 and float(r["all_found"]) == 1.0 for r in rows)


def test_the_quadrotor_explores_along_the_map_goals_steepest_path_and_the_modulator_sees_each_goals(search_episode):
    from wtfg.tasks.search.modulated import GRADIENT_CLIP, features
    from wtfg.tasks.search.policies import PolicyConfig, make_policy

    from wtfg.rules import steepest_step

    env = SearchConfig(targets=3, max_steps=60)
    tr = search_episode("max-grad", 2, env)
    from wtfg.tasks.search.graph import build_search_graph

    names = build_search_graph(env)[1]
    policy = make_policy("max-grad", names, env)
    checked = 0
    for result in tr.results:
        # independent reference: every path of the map goal into the drone, the largest norm by hand
        mine = [(float(g.norm()), g) for p, g, ok in zip(result.paths.paths, result.paths.gradients,
                                                          result.paths.available)
                if p.goal == names.map_goal and p.action == names.drone_action and ok]
        want = -PolicyConfig().drone_gain * max(mine, key=lambda t: t[0])[1] if mine else torch.zeros(2)
        assert torch.allclose(policy.explore(result), want.to(torch.float64))
        for goal in names.goals:
            theirs = [g for p, g, ok in zip(result.paths.paths, result.paths.gradients, result.paths.available)
                      if p.goal == goal and p.action == names.ground_action and ok]
            best = max(theirs, key=lambda g: float(g.norm())) if theirs else torch.zeros(2, dtype=torch.float64)
            assert torch.equal(steepest_step(result.paths.for_action(names.ground_action), goal=goal), best)
            checked += bool(theirs)
    assert checked > 10
    # the features' gradient columns are those steepest paths, scaled by kappa_base / speed
    result = tr.results[-2]
    inp = features(result, names, env, np.zeros(2), 0, 100.0)
    for k, goal in enumerate(names.goals):
        g = steepest_step(result.paths.for_action(names.ground_action), goal=goal).numpy() * 100.0 / env.ground_speed
        assert np.allclose(inp.paths[0, 0, k, :2].numpy(), np.clip(g[:2], -GRADIENT_CLIP, GRADIENT_CLIP), atol=1e-5)


def test_with_a_strong_steepest_prior_the_untrained_selector_makes_aicons_choice(search_episode):
    # the gradient features must keep the norms AICON ranks by (a tight clip flattened the largest)
    from wtfg.tasks.search.graph import build_search_graph
    from wtfg.tasks.search.modulated import features, modulator

    from wtfg.rules import steepest_step

    env = SearchConfig(targets=4, max_steps=80)
    names = build_search_graph(env)[1]
    tr = search_episode("aicon", 4, env)
    torch.manual_seed(0)
    policy = modulator(steepest_prior=200.0).eval()
    compared = 0
    for result in tr.results:
        live = [k for k, g in enumerate(names.goals) if result.goal_available[g]]
        if len(live) < 2:
            continue
        paths = result.paths.for_action(names.ground_action)
        norms = {k: float(steepest_step(paths, goal=names.goals[k]).norm()) for k in live}
        first, second = sorted(norms.values())[-2:][::-1]
        if first < 1.05 * second:  # near ties are the random network's to break
            continue
        with torch.no_grad():
            d = policy(features(result, names, env, np.zeros(2), 0, policy.head.kappa_base), greedy=True)
        assert int(d.selection[0, 0]) == max(norms, key=norms.get)
        compared += 1
    assert compared > 10
