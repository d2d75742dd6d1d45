"""The handover's learned task factor: "stay" labels, the state-read expert, the context, the shipped selector.

Most fast tests need no simulator (hand-made graph steps and observations, or fake collected rows
for the DAgger rounds); the shipped selector
runs one 30-step episode; the tests that collect rows or run full episodes are marked slow.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from wtfg.tasks.handover.candidates import Candidates, soft_label
from wtfg.tasks.handover.expert import CARRY_Z, ScriptedExpert
from wtfg.tasks.handover.graph import build_graph
from wtfg.tasks.handover.learned import (
    CHOICES,
    FEATURES,
    STAY,
    SelectorPolicy,
    arm_context,
    arm_inputs,
    reference_box,
    selector,
    stay_label,
)
from wtfg.tasks.handover.obstacles import Box, padded_aabbs
from wtfg.tasks.handover.training import StateExpert

WALL = Box("reference", (0.02, 0.0, 0.98), (0.13, 0.03, 0.18))


def _graph_step(wall: Box = WALL):
    graph = build_graph().build()
    boxes, _ = padded_aabbs([wall])
    z = {"object_pos": [0.0, -0.3, 0.82], "obstacles": boxes.reshape(-1), "ee_pos_g": [0.0, -0.16, 1.01],
         "ee_pos_r": [0.0, 0.16, 1.01], "grip_force_g": [0.0], "grip_force_r": [0.0]}
    for _ in range(3):
        result = graph.step(z)
    return graph, result


def _candidates(gains=None) -> Candidates:
    d = torch.eye(3, dtype=torch.float64)
    directions = torch.cat([d, torch.zeros(4, 3, dtype=torch.float64)])
    valid = torch.tensor([True, True, True, False, False, False, False])
    g = torch.ones(7, dtype=torch.float64) if gains is None else torch.as_tensor(gains, dtype=torch.float64)
    return Candidates("giver", directions, valid, g, torch.zeros(3, 3), 0)


def test_slow_and_still_commands_are_labelled_stay_fast_ones_move():
    c, speed = _candidates(), 0.6
    fast = np.array([1.2, 0.0, 0.0])  # faster than the controller moves: all "move along x"
    lab = stay_label(soft_label(c, fast).label, fast, c.gains.numpy(), speed)
    assert lab.shape == (CHOICES,) and lab.sum() == pytest.approx(1.0) and lab[0] == pytest.approx(1.0)
    slow = np.array([0.0, 0.15, 0.0])  # a quarter of the controller's speed: stay three steps in four
    lab = stay_label(soft_label(c, slow).label, slow, c.gains.numpy(), speed)
    assert lab[1] == pytest.approx(0.25) and lab[STAY] == pytest.approx(0.75)
    # A gated candidate (half speed) has to move twice as often for the same demonstrated speed.
    half = _candidates([1.0, 0.5, 1.0, 1, 1, 1, 1])
    lab = stay_label(soft_label(half, slow).label, slow, half.gains.numpy(), speed)
    assert lab[1] == pytest.approx(0.5)
    # Holding still with a direction the candidates cannot explain is "stay"; moving that way is dropped.
    assert stay_label(None, np.array([0.0, 0.0, -0.01]), c.gains.numpy(), speed)[STAY] == 1.0
    assert stay_label(None, np.array([0.0, 0.0, -1.0]), c.gains.numpy(), speed) is None


def test_stay_is_always_selectable_and_executes_no_motion():
    graph, result = _graph_step()
    x, mask, cand = arm_inputs(graph, result, 0)
    assert x.shape == (FEATURES,) and mask.shape == (CHOICES,) and mask[STAY]
    assert np.array_equal(mask[:STAY], cand.valid.numpy())
    model = selector()
    with torch.no_grad():  # a selector that prefers "stay" above everything
        last = model.net[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0] * STAY + [5.0]))
    policy = SelectorPolicy(model)
    out = policy(graph, result, {})
    assert torch.equal(out["disp_g"], torch.zeros(3, dtype=torch.float64))
    assert torch.equal(out["disp_r"], torch.zeros(3, dtype=torch.float64))
    assert policy.records[-1].choice == {"giver": None, "receiver": None}
    # "Stay" the single most likely choice but under half the probability: the arm moves.
    n = int(mask[:STAY].sum())
    assert n >= 3
    with torch.no_grad():
        last.bias.copy_(torch.tensor([0.0] * STAY + [1.0]))  # P(stay) = e / (e + n) < 1/2
    choice, _ = policy.choose(graph, result, 0)
    assert choice is not None and bool(cand.valid[choice])


def test_context_carries_the_wall_the_handover_point_depends_on():
    graph, result = _graph_step()
    box = reference_box(graph)
    assert np.allclose(box, [*WALL.center, *WALL.half_size])
    moved = Box("reference", (0.1, 0.0, 0.98), (0.16, 0.03, 0.18))
    graph2, result2 = _graph_step(moved)
    a, b = arm_context(result.beliefs, 0, box), arm_context(result2.beliefs, 0, reference_box(graph2))
    assert not np.allclose(a, b)  # the same arm and object beside a different wall: a different context
    assert arm_context(result.beliefs, 1, box)[-1] == 1.0 and a[-1] == 0.0
    with pytest.raises(ValueError, match="arm_index"):
        arm_context(result.beliefs, 2, box)
    with pytest.raises(ValueError, match="step the graph"):
        reference_box(build_graph().build())


def _obs(ee_g, ee_r, obj, grasping=(0, 0)):
    obj = np.asarray(obj, float)
    return {"ee_pos": np.array([ee_g, ee_r], float), "object_pos": obj,
            "grasp_points": np.array([obj + [0, -0.05, 0.0], obj + [0, 0.07, 0.0]]),
            "grasping": np.array(grasping), "grip_force": 36.0 * np.array(grasping, float)}


def test_state_expert_labels_states_the_scripted_expert_never_visits():
    scenario = SimpleNamespace(obstacles=(WALL,))
    st = StateExpert(0)
    st.reset(scenario, 0)
    # The giver already holds the object far above the carry height (the offline selector's drift):
    # the scripted expert, whose phase is a history, still says "approach" and asks to go 10 cm
    # above the grasp point; the state-read expert brings the object down to the carry height.
    high = _obs([0.15, -0.35, 1.40], [0.0, 0.3, 1.0], [0.15, -0.30, 1.40], grasping=(1, 0))
    for _ in range(5):
        d = st.commands(high)
    assert st.state.giver == "lift" and d[0][2] == -1.0
    scripted = ScriptedExpert(0)
    scripted.reset(scenario, 0)
    assert scripted.targets(high)[0][2] == pytest.approx(1.40 + 0.10)
    assert scripted.state.giver == "approach"
    # At carry height beside the wall, on the +x side: move sideways to the +x handover point.
    side = _obs([0.1, -0.35, CARRY_Z], [0.0, 0.3, 1.0], [0.1, -0.30, CARRY_Z], grasping=(1, 0))
    d = st.commands(side)
    assert st.state.giver == "sideways" and st.state.side == 1.0 and d[0][0] > 0.9
    mirrored = _obs([-0.1, -0.35, CARRY_Z], [0.0, 0.3, 1.0], [-0.1, -0.30, CARRY_Z], grasping=(1, 0))
    d = st.commands(mirrored)
    assert st.state.side == -1.0 and d[0][0] < -0.9
    # Object at the handover point: the giver holds it, the receiver goes above its grasp point.
    hp = st.handover_point()
    at = _obs(hp + [0, -0.05, 0], [hp[0], 0.3, 1.0], hp, grasping=(1, 0))
    d = st.commands(at)
    assert st.state.giver == "transfer" and st.state.receiver == "approach"
    assert np.linalg.norm(d[0]) < 0.2 and d[1][1] < -0.9
    # The giver's fingers are off before the receiver's have closed on the handle: the giver moves off
    # (it does not go back for its grasp point) and the receiver keeps going for the handle.
    taking = _obs(hp + [0, -0.05, 0], hp + [0, 0.07, 0.02], hp, grasping=(0, 0))
    d = st.commands(taking)
    assert st.state.giver == "retreat" and st.state.receiver in ("descend", "close")
    assert d[0][1] < 0 and np.linalg.norm(d[1]) < 0.5
    # The receiver holds it: the giver stays until its fingers are off, and the receiver holds still.
    held = _obs(hp + [0, -0.05, 0], hp + [0, 0.07, 0], hp, grasping=(1, 1))
    d = st.commands(held)
    assert (st.state.giver, st.state.receiver) == ("release", "hold") and np.allclose(d, 0)


def test_state_expert_corrects_a_sagging_or_overshooting_carry_on_both_axes():
    scenario = SimpleNamespace(obstacles=(WALL,))
    st = StateExpert(0)
    st.reset(scenario, 0)
    hp = st.handover_point()
    assert hp[0] > WALL.center[0]  # the object is on the +x side of the wall: the +x handover point
    # Carried past the handover point and sagged 8 cm below the carry height (the selector's drift):
    # rise and come back along x together, not only one of them.
    past = _obs([hp[0] + 0.25, -0.35, CARRY_Z - 0.08], [0.0, 0.3, 1.0], [hp[0] + 0.25, -0.30, CARRY_Z - 0.08],
                grasping=(1, 0))
    d = st.commands(past)
    assert st.state.giver == "lift" and d[0][2] > 0.9 and d[0][0] < -0.9 and abs(d[0][1]) < 1e-9
    # Just off the table the lift stays straight up (moving sideways there drags the object along it).
    low = _obs([0.05, -0.35, 0.86], [0.0, 0.3, 1.0], [0.05, -0.30, 0.86], grasping=(1, 0))
    d = st.commands(low)
    assert st.state.giver == "lift" and d[0][2] == 1.0 and np.allclose(d[0][:2], 0.0)


def test_handover_dagger_rounds_follow_the_schedule_and_keep_every_round(tmp_path, monkeypatch):
    """The handover's rounds on :func:`wtfg.dagger.dagger`, with the simulator replaced by fake rows."""
    import wtfg.tasks.handover.env as handover_env
    import wtfg.tasks.handover.training as training

    from wtfg.models import load_policy

    calls = []

    class NoEnv:
        def __init__(self, config):
            pass

        def close(self):
            calls.append("closed")

    def fake_collect(seeds, model=None, beta=1.0, *, env=None, progress=False):
        seeds = list(seeds)
        calls.append((seeds, model is None, beta))
        rng = np.random.default_rng(seeds[0])
        n = 6 * len(seeds)
        labels = rng.random((n, CHOICES))
        rows = {"inputs": rng.standard_normal((n, FEATURES)), "valid": np.ones((n, CHOICES), bool),
                "labels": labels / labels.sum(1, keepdims=True), "episode": np.repeat(seeds, 6)}
        return rows, [{"seed": s, "success": s % 2 == 0} for s in seeds]

    monkeypatch.setattr(handover_env, "HandoverEnv", NoEnv)
    monkeypatch.setattr(training, "collect", fake_collect)
    rec = training.train_dagger(tmp_path, seed=2, demos=3, rounds=2, episodes=2, epochs=2)
    # round 0: the expert alone on seeds 2000-2002; round k: the last selector, beta 0.5^k, the next seeds
    assert calls == [([2000, 2001, 2002], True, 1.0), ([2003, 2004], False, 0.5), ([2005, 2006], False, 0.25),
                     "closed"]
    assert [(r["round"], r["beta"], r["successes"], r["episodes"], r["rows"]) for r in rec["rounds"]] == [
        (0, 1.0, 2, 3, 18), (1, 0.5, 1, 2, 30), (2, 0.25, 1, 2, 42)]
    assert rec["samples"] == 42 and rec["episodes"] == 7
    rows = np.load(tmp_path / "rows.npz")
    assert list(rows["episode"]) == list(np.repeat(range(2000, 2007), 6))
    assert len(np.load(tmp_path / "round_1" / "rows.npz")["labels"]) == 30 and not (tmp_path / "round_0").exists()
    for d in (tmp_path, tmp_path / "round_1", tmp_path / "round_2"):
        load_policy(selector, "handover", "ld", d / "model.pt")
    with pytest.raises(ValueError, match="rounds"):
        training.train_dagger(tmp_path, rounds=-1)


@pytest.fixture(scope="module")
def env(handover_env):
    return handover_env  # HANDOVER_HORIZON: the default 30 steps


def test_shipped_selector_loads_and_runs_a_short_episode(env):
    from wtfg.tasks.handover.episodes import HandoverEpisodes

    from wtfg.episodes import play

    with HandoverEpisodes({"env": env.config}, env=env) as eps:
        ep = play(eps, "ld", 100)
    assert ep.metrics["steps"] == 30 and np.isfinite(ep.metrics["receiver_distance"])
    assert sum(ep.details["choices"]["giver"].values()) > 0  # it moved the giver along candidates


@pytest.mark.slow
def test_collected_rows_train_a_selector_that_beats_uniform(env, tmp_path):
    from wtfg.tasks.handover.learned import demo_arrays, train_ld
    from wtfg.tasks.handover.training import collect

    from wtfg.models import load_policy
    from wtfg.modulator import soft_label_cross_entropy
    from wtfg.supervised import episode_split

    rows, recs = collect(range(2), env=env)
    assert len(recs) == 2 and rows["labels"].shape[1] == CHOICES
    assert np.allclose(rows["labels"].sum(1), 1.0)
    np.savez(tmp_path / "rows.npz", **rows)
    rec = train_ld(tmp_path, tmp_path / "ld", epochs=150)
    assert rec["episodes"] == 2 and rec["samples"] == len(rows["labels"])
    model = load_policy(selector, "handover", "ld", tmp_path / "ld" / "model.pt")
    a = demo_arrays(tmp_path)
    train, _ = episode_split(a["episodes"], 0.2, 0)
    with torch.no_grad():
        fitted = soft_label_cross_entropy(model(a["inputs"][train], a["valid"][train]), a["labels"][train])
        valid = a["valid"][train].float()
        uniform = soft_label_cross_entropy(torch.log(valid / valid.sum(1, keepdim=True)), a["labels"][train])
    assert fitted < 0.8 * uniform, (float(fitted), float(uniform))
    with pytest.raises(FileNotFoundError, match="rows.npz"):
        demo_arrays(tmp_path / "nothing")


@pytest.mark.slow
def test_shipped_selector_completes_held_out_handovers(tmp_path):
    """Seeds 100-102, none used in training (0-41): measured 1/3 (10/20 on seeds 100-119; the selector
    trained offline on the scripted expert's demonstrations completed none)."""
    from wtfg.tasks.handover.task import TASK

    from wtfg.episodes import run_episodes

    torch.set_num_threads(1)
    s = run_episodes(TASK, "ld", None, tmp_path, episodes=3, seed=100, log=False, plot=False)
    outcome = [(r["seed"], r["success"], r["receiver_distance"]) for r in s["episodes"]]
    assert sum(r["success"] for r in s["episodes"]) >= 1, outcome
