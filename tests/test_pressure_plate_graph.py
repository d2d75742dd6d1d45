"""The pressure-plate graph: built from the shared sub-builders unchanged plus new components; its cost and paths."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from wtfg.tasks.planar import builders
from wtfg.tasks.pressure_plate.driver import PressurePlateDriver
from wtfg.tasks.pressure_plate.env import PressurePlateConfig, PressurePlateEnv
from wtfg.tasks.pressure_plate.expert import PressurePlateExpert
from wtfg.tasks.pressure_plate.graph import TARGETS, build_pressure_plate_graph, target_cost
from wtfg.tasks.pressure_plate.policies import Expert

from wtfg import Graph, RecursiveEstimator
from wtfg.belief import Belief
from wtfg.components import Goal
from wtfg.interconnection import Interconnection

BUILDERS = ("add_localisation", "add_occupancy_mapping", "add_cross_robot_targets", "add_abs2rel_framing",
            "add_lidar_fixes")


def _kind(c):
    """What makes two components the same kind: type, dimensions, inputs, process model and noise."""
    if isinstance(c, RecursiveEstimator):
        return ("estimator", c.dim, type(c.process).__name__, tuple(c.process.controls), c.Q.tolist())
    if isinstance(c, Interconnection):
        return (type(c).__name__, tuple(c.inputs), tuple(getattr(c, "updates", ()) or ()))
    if isinstance(c, Goal):
        return ("goal", c.inputs)
    return (type(c).__name__, getattr(c, "dim", None))


@pytest.mark.parametrize("robots, obstacles", [(3, 0), (2, 1)])
def test_the_graph_calls_the_search_sub_builders_and_their_components_are_identical_in_kind(
        monkeypatch, robots, obstacles):
    calls = {b: [] for b in BUILDERS}
    for b in BUILDERS:
        real = getattr(builders, b)

        def spy(graph, *args, _real=real, _name=b, **kw):
            before = set(graph._components)
            out = _real(graph, *args, **kw)
            made = {n: graph[n] for n in set(graph._components) - before}
            calls[_name].append((args, kw, made))
            return out

        monkeypatch.setattr(builders, b, spy)
    env = PressurePlateConfig(robots=robots, obstacles=obstacles)
    graph, names = build_pressure_plate_graph(env)
    monkeypatch.undo()
    counts = {b: len(v) for b, v in calls.items()}
    assert counts == {"add_localisation": robots + 1, "add_occupancy_mapping": 1,
                      "add_cross_robot_targets": 3 + (obstacles > 0),
                      "add_abs2rel_framing": robots * (1 + (obstacles > 0)), "add_lidar_fixes": robots}
    by_builders = {}
    for b, made_calls in calls.items():
        for args, kw, made in made_calls:
            fresh = Graph()
            getattr(builders, b)(fresh, *args, **kw)  # the real builder, called directly on an empty graph
            assert set(fresh._components) == set(made)
            for n, c in made.items():
                assert type(fresh[n]) is type(c) and _kind(fresh[n]) == _kind(c), n
            by_builders.update(made)
    rest = set(graph._components) - set(by_builders)
    new = {"door_open_seen", "door_state", "door_state_fix"} | {g for gs in names.goals for g in gs} | {
        g for gs in names.clearance_goals for g in gs}
    assert rest == new  # everything else the pressure-plate graph holds came from the shared sub-builders
    assert names.map_goal in by_builders and names.occupancy[0] in by_builders
    assert {r for rs in names.relatives for r in rs} <= set(by_builders)


def test_four_goals_per_robot_in_target_order_and_the_d3_cost():
    graph, names = build_pressure_plate_graph(PressurePlateConfig(robots=4))
    assert len(names.goals) == 4 and all(len(g) == 4 for g in names.goals)
    for i, gs in enumerate(names.goals):
        assert gs == tuple(f"robot_{i}_to_{t}" for t in TARGETS)
        assert all(graph[g].inputs[0] == names.relatives[i][k] for k, g in enumerate(gs))
    # g = |‖x‖ - d| + ½‖x‖² + w tr Σ, its gradient x/‖x‖ + x (d = 0), against the closed form
    x = torch.tensor([0.3, -0.4], dtype=torch.float64, requires_grad=True)
    cov = torch.diag(torch.tensor([0.02, 0.03], dtype=torch.float64))
    g = target_cost(0.0, 0.01)(Belief(x, cov))
    assert float(g.detach()) == pytest.approx(0.5 + 0.5 * 0.25 + 0.01 * 0.05, abs=1e-7)
    (grad,) = torch.autograd.grad(g, x)
    assert torch.allclose(grad, x.detach() / 0.5 + x.detach(), atol=1e-6)
    g2 = target_cost(0.2, 0.0)(Belief(x.detach(), cov))
    assert float(g2) == pytest.approx(0.3 + 0.125, abs=1e-7)
    g3 = target_cost(0.0, 0.0, offset=(0.1, 0.0))(Belief(torch.tensor([-0.1, 0.0], dtype=torch.float64), cov))
    assert float(g3) == pytest.approx(0.0, abs=1e-3)  # the pinned door target: zero 0.1 m past the estimate


def _run(env, steps, seed=0):
    g, names = build_pressure_plate_graph(env)
    world = g.build()
    driver = PressurePlateDriver(PressurePlateEnv(env), names)
    policy = Expert(names, env)
    frame = driver.reset(seed)
    out = []
    for _ in range(steps):
        r = world.step(frame.measurements, frame.actions)
        out.append((frame, r))
        acts = policy(world, r, None)
        frame = driver.step({k: v.numpy() for k, v in acts.items()})
    return names, out


def test_estimates_track_the_truth_and_each_goal_pulls_its_robot_towards_its_target():
    env = PressurePlateConfig(robots=2)
    names, out = _run(env, 25, seed=0)
    frame, r = out[-1]
    t = frame.ground_truth
    for i, robot in enumerate(names.robots):
        assert np.linalg.norm(r.beliefs[robot].mean.numpy() - t["robots"][i]) < 0.05
    for e in ("door", "goal"):
        assert np.linalg.norm(r.beliefs[e].mean.numpy() - t[e]) < 0.05
    located = [p for p in names.plates if float(r.beliefs[p].cov.diagonal().max()) ** 0.5 < 0.1]
    assert located, "the quadrotor should have charted a plate within 25 steps"
    for p in located:
        assert np.linalg.norm(r.beliefs[p].mean.numpy() - t[p]) < 0.05
    for i, action in enumerate(names.actions):
        for k, goal in enumerate(names.goals[i]):
            if not r.goal_available[goal]:
                continue
            target = t[TARGETS[k]] + (np.array([env.wall_thickness / 2 + 0.05, 0.0]) if TARGETS[k] == "door" else 0)
            v = -r.paths.goal_total(goal, action).numpy()
            d = target - t["robots"][i]
            assert v @ d / (np.linalg.norm(v) * np.linalg.norm(d)) > 0.95, goal  # descent points at the target


def test_door_goal_only_while_in_the_left_room_and_plate_goals_once_charted():
    env = PressurePlateConfig(robots=2)
    names, out = _run(env, 3, seed=1)
    frame, r = out[0]
    assert not any(r.goal_available[g[0]] for g in names.goals)  # nothing charted at the very first step
    g, names = build_pressure_plate_graph(env)
    door_goal = g[names.goals[0][2]]
    cov = torch.eye(2, dtype=torch.float64) * 1e-4
    left = Belief(torch.tensor([0.5, 0.0], dtype=torch.float64), cov)  # the door lies right of the robot
    right = Belief(torch.tensor([-0.5, 0.0], dtype=torch.float64), cov)
    world = Belief(torch.zeros(2, dtype=torch.float64), cov)
    assert door_goal.available(left, world) and not door_goal.available(right, world)


@pytest.mark.parametrize("robots", [2, 6])
def test_the_same_code_runs_from_two_to_six_robots(robots):
    env = PressurePlateConfig(robots=robots)
    names, out = _run(env, 4)
    _, r = out[-1]
    assert len(names.robots) == robots
    assert len([p for p in r.paths.paths if p.action in names.actions]) == robots * 8
    expert = PressurePlateExpert(names, env.plate_radius)
    assert len(expert.labels(r)) == robots


def test_expert_path_labels_name_the_steepest_path_of_the_labelled_goal():
    env = PressurePlateConfig(robots=3)
    names, out = _run(env, 6)
    _, r = out[-1]
    expert = PressurePlateExpert(names, env.plate_radius)
    goals = expert.label_goals(r)
    for action, idx in expert.path_labels(r).items():
        ap = r.paths.for_action(action)
        assert ap.paths[idx].goal == goals[action]
        same = [k for k, p in enumerate(ap.paths) if p.goal == goals[action]]
        assert float(ap.gradients[idx].norm()) == max(float(ap.gradients[k].norm()) for k in same)
