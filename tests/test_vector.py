"""Vectorised episodes (:mod:`wtfg.vector`): the batched torch graph gives the GTSAM graph's episodes.

Every task's AICON policy (and the pressure-plate expert, whose episodes reach later stages) is
played on the same seeds by :func:`wtfg.episodes.play` on the task's GTSAM graph and by
:func:`wtfg.vector.play_batched`; the episodes must agree step by step (the actions applied over
the first 100 steps, to 1e-6) and in their metrics (integer-valued ones exactly, continuous ones to
1e-4 relative). The fast
suite plays short episodes; the ``slow`` cases play each task's default configuration, 10
episodes each.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from wtfg.batched import BatchedGraph
from wtfg.episodes import play
from wtfg.task import get_task
from wtfg.vector import play_batched, stack_measurements

NEEDS = {"search": "pymunk", "pressure-plate": "pymunk", "handover": "robosuite"}
ACTION_TOL, ACTION_STEPS, METRIC_TOL = 1e-6, 100, 1e-4
"""The applied actions agree to ``ACTION_TOL`` (relative to the speed) over an episode's first
``ACTION_STEPS`` steps, the continuous metrics to ``METRIC_TOL`` relative, the integer-valued ones
(success, stage, steps) exactly. The GTSAM graph's fixed-lag smoothers and the batched filters differ
by round-off per step (1e-12), and closed-loop control through contacts can grow such a difference
without bound: on the default pressure-plate episode of seed 105 the AICON robots' velocities are
1.1e-6 apart at step 156 and 1.1e-4 at step 171 (same stage, same return); the handover's receiver
distance ends 4e-6 relative apart on seed 105."""


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    from wtfg.threads import one_thread

    one_thread(1)


def _configs(task, smoke):
    return task.smoke_configs() if smoke else task.default_configs()


def _reference(task, policy, seeds, configs):
    with task.episodes(configs) as eps:
        return [play(eps, policy, s, keep=True) for s in seeds]


def _same_episode(a, b):
    assert a.seed == b.seed
    assert set(a.metrics) == set(b.metrics)
    for k, want in b.metrics.items():
        got = a.metrics[k]
        if float(want).is_integer():  # success, stage, steps, counts: exactly
            assert got == want, (a.seed, k, got, want)
        else:  # fractions and distances
            assert math.isclose(got, want, rel_tol=METRIC_TOL, abs_tol=1e-9), (a.seed, k, got, want)
    fa, fb = a.rollout.frames, b.rollout.frames
    assert len(fa) == len(fb), (a.seed, len(fa), len(fb))
    moved = 0.0
    for x, y in zip(fa[:ACTION_STEPS], fb[:ACTION_STEPS]):
        for n, v in y.actions.items():
            d = np.abs(np.asarray(x.actions[n]) - np.asarray(v)).max()
            assert d <= ACTION_TOL * max(1.0, float(np.abs(v).max())), (a.seed, x.step, n, d)
            moved = max(moved, float(np.abs(v).max()))
    assert moved > 0, f"seed {a.seed}: no action ever moved; the comparison tested nothing"


CASES = [
    ("search", "aicon", 4, False),
    ("pressure-plate", "aicon", 4, True),
    ("pressure-plate", "expert", 3, True),
    ("handover", "aicon", 2, True),
    pytest.param("search", "aicon", 10, False, marks=pytest.mark.slow),
    pytest.param("pressure-plate", "aicon", 10, False, marks=pytest.mark.slow),
    pytest.param("pressure-plate", "expert", 10, False, marks=pytest.mark.slow),
    pytest.param("handover", "aicon", 10, False, marks=pytest.mark.slow),
]


@pytest.mark.parametrize(("name", "policy", "episodes", "smoke"), CASES)
def test_batched_episodes_equal_the_gtsam_graphs_episodes(name, policy, episodes, smoke):
    pytest.importorskip(NEEDS[name])
    task = get_task(name)
    configs = _configs(task, smoke)
    seeds = list(range(100, 100 + episodes))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the gates' once-per-run notes, robosuite's
        batched = play_batched(task, policy, seeds, configs, batch=min(4, episodes), keep=True)
        reference = _reference(task, policy, seeds, configs)
    assert [e.seed for e in batched] == seeds
    for a, b in zip(batched, reference):
        _same_episode(a, b)
    if not smoke and name == "search":  # the default search episodes end at different steps: auto-reset ran
        assert len({e.metrics["steps"] for e in batched}) > 1


def test_results_do_not_depend_on_the_batch_and_come_in_seed_order():
    task = get_task("search")
    configs = task.smoke_configs()
    seeds = [7, 3, 11, 5, 9]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        runs = {b: play_batched(task, "max-grad", seeds, configs, batch=b, keep=True) for b in (1, 2, 5)}
    for b, eps in runs.items():
        assert [e.seed for e in eps] == seeds, b
        for e, ref in zip(eps, runs[1]):
            assert e.metrics == pytest.approx(ref.metrics, rel=1e-12, abs=1e-12), (b, e.seed)
            for x, y in zip(e.rollout.frames, ref.rollout.frames):
                for n in y.actions:
                    np.testing.assert_allclose(x.actions[n], y.actions[n], rtol=0, atol=1e-10)


def test_play_batched_refuses_bad_input():
    with pytest.raises(ValueError, match="positive integer"):
        play_batched("search", "aicon", [0], batch=0)
    with pytest.raises(ValueError, match="no policy 'nope'"):
        play_batched("search", "nope", [0])
    assert play_batched("search", "aicon", []) == []


def _demo_graph():
    from wtfg.factors import DirectMeasurement, Velocity

    import wtfg

    return wtfg.Graph().add(
        wtfg.Action("v", 2), wtfg.Sensor("p", 2, 0.01),
        wtfg.RecursiveEstimator("x", 2, ([0, 0], [1, 1]), Velocity("v", 0.1), process_noise=1e-3),
        DirectMeasurement("x_p", "x", "p", 2),
        wtfg.Goal("home", ("x",), lambda x: (x.mean ** 2).sum()),
    ).build()


def test_stepping_a_subset_of_copies_leaves_the_others_exactly_as_they_were():
    g = _demo_graph()
    rng = np.random.default_rng(0)
    full, alone = BatchedGraph(g, batch=5), BatchedGraph(g, batch=2)
    for _ in range(3):  # some history first, different per copy
        full.step({"p": torch.from_numpy(0.05 * rng.normal(size=(5, 2)))},
                  {"v": torch.from_numpy(rng.normal(size=(5, 2)))})
    for n in full.order:
        alone.mean[n], alone.cov[n] = full.mean[n][[1, 3]].clone(), full.cov[n][[1, 3]].clone()
    alone.step_count = full.step_count[[1, 3]].clone()
    before = {n: (full.mean[n].clone(), full.cov[n].clone()) for n in full.order}
    z, u = torch.from_numpy(0.05 * rng.normal(size=(2, 2))), torch.from_numpy(rng.normal(size=(2, 2)))
    out = full.step({"p": z}, {"v": u}, envs=[3, 1])  # indices in any order: rows in increasing copy order
    ref = alone.step({"p": z}, {"v": u})
    torch.testing.assert_close(out.beliefs["x"].mean, ref.beliefs["x"].mean, rtol=0, atol=0)
    torch.testing.assert_close(out.paths.stacked(), ref.paths.stacked(), rtol=0, atol=0)
    for n in full.order:
        for k in (0, 2, 4):
            assert torch.equal(full.mean[n][k], before[n][0][k]) and torch.equal(full.cov[n][k], before[n][1][k])
        torch.testing.assert_close(full.mean[n][[1, 3]], ref.beliefs[n].mean, rtol=0, atol=0)
    assert full.step_count.tolist() == [3, 4, 3, 4, 3]
    assert not any(bool(r.any()) for r in full.rejections.values())  # every reading was used
    with pytest.raises(ValueError, match="no copy selected"):
        full.step({"p": z[:0]}, envs=torch.zeros(5, dtype=torch.bool))


def test_stack_measurements_marks_missing_readings_and_names_a_wrong_size():
    from wtfg.drivers import Frame

    g = _demo_graph()
    frames = [Frame(0, 0.0, {"p": [1.0, 2.0]}), Frame(0, 0.0, {})]
    z = stack_measurements(frames, g.sensors)
    assert z["p"][0].tolist() == [1.0, 2.0] and np.isnan(z["p"][1]).all()
    with pytest.raises(ValueError, match="sensor 'p': frame 0"):
        stack_measurements([Frame(0, 0.0, {"p": [1.0, 2.0, 3.0]})], g.sensors)


def test_wtfg_run_batch_gives_the_same_summary_without_logs(tmp_path, capsys):
    import json

    from wtfg.cli import main

    for b in (1, 3):
        assert main(["run", "search", "--targets", "2", "--max-steps", "40", "--episodes", "3", "--seed", "4",
                     "--batch", str(b), "--out", str(tmp_path / f"b{b}"), "--quiet"]) == 0
    one, three = (json.loads((tmp_path / f"b{b}" / "summary.json").read_text()) for b in (1, 3))
    assert [e["seed"] for e in three["episodes"]] == [4, 5, 6]
    for a, b in zip(one["episodes"], three["episodes"]):
        assert a == pytest.approx(b, rel=1e-9)
    assert any(e["found_fraction"] > 0 for e in one["episodes"])
    assert three["options"]["run"]["batch"] == 3
    assert not list((tmp_path / "b3").glob("*.mcap")) and list((tmp_path / "b1").glob("*.mcap"))
    capsys.readouterr()
    assert main(["run", "search", "--batch", "0", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "--batch is the number of environments" in capsys.readouterr().err


def test_iterated_updates_give_the_demo_the_gtsam_smoothers_success():
    """On the demo's range–bearing sighting one Gauss–Newton step is poor (the GTSAM smoother re-solves its
    window); three iterated-EKF steps per update reach the target where GTSAM does."""
    task = get_task("demo")
    seeds = list(range(100, 106))
    gtsam = _reference(task, "aicon", seeds, task.default_configs())
    one, three = (play_batched(task, "aicon", seeds, batch=6, iterations=k) for k in (1, 3))
    assert all(e.metrics["success"] == 1.0 for e in gtsam)
    assert sum(e.metrics["success"] for e in one) < len(seeds)  # the EKF alone misses the target
    assert all(e.metrics["success"] == 1.0 for e in three)
    assert max(e.metrics["target_error"] for e in three) < 0.05
    with pytest.raises(ValueError, match="Gauss–Newton"):
        play_batched(task, "aicon", seeds, batch=2, iterations=0)
