"""Graph validation: clear GraphErrors that name the offending component and the problem."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from wtfg.factors import DirectMeasurement, Velocity

from wtfg import Action, FunctionInterconnection, Goal, Graph, GraphError, RecursiveEstimator, Sensor

DT = 0.1


def base_components():
    """A valid graph: action v drives x, the sensor pos_sensor reads x, the goal reaches x."""
    return [
        Action("v", 2),
        Sensor("pos_sensor", 2, 0.1),
        RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("v", DT), 1e-3),
        DirectMeasurement("meas", "x", "pos_sensor", 2),
        Goal("reach", ("x",), lambda b: (b.mean**2).sum()),
    ]


def build(*extra, drop=()):
    comps = [c for c in base_components() if c.name not in drop]
    return Graph().add(*comps, *extra).build()


def test_valid_base_graph_builds_and_steps():
    world = build()
    res = world.step({"pos_sensor": [0.1, 0.2]}, {"v": [1.0, 0.0]})
    assert res.step == 1 and set(res.beliefs) == {"x"}


def test_last_measurements_are_the_validated_readings_of_the_last_step():
    world = build()
    assert world.last_measurements is None
    world.step({"pos_sensor": [0.1, 0.2]}, {"v": [1.0, 0.0]})
    z = world.last_measurements
    assert set(z) == {"pos_sensor"} and z["pos_sensor"].reshape(-1).tolist() == [0.1, 0.2]
    world.step({"pos_sensor": None})
    assert world.last_measurements == {}  # a missing reading is absent
    world.reset()
    assert world.last_measurements is None


# ---------------------------------------------------------------------------------------------
# unknown names


def test_unknown_interconnection_input_names_it_with_a_did_you_mean_hint():
    bad = DirectMeasurement("meas", "x", "pos_sensr", 2)
    with pytest.raises(GraphError) as info:
        build(bad, drop=("meas",))
    msg = str(info.value)
    assert "interconnection 'meas'" in msg and "'pos_sensr'" in msg and "no such component" in msg
    assert "did you mean 'pos_sensor'?" in msg


def test_unknown_goal_input_and_process_control_are_reported_together():
    goal = Goal("reach", ("xx",), lambda b: (b.mean**2).sum())
    est = RecursiveEstimator("y", 1, ([0.0], [1.0]), Velocity("vv", DT, gain=[[1.0, 0.0]]), 1e-3)
    with pytest.raises(GraphError) as info:
        build(goal, est, drop=("reach",))
    msg = str(info.value)
    assert "goal 'reach' names 'xx' as an input estimator" in msg and "did you mean 'x'?" in msg
    assert "estimator 'y' process model names 'vv' as a control" in msg and "did you mean 'v'?" in msg
    assert msg.count("\n  - ") >= 2  # every problem is listed


def test_unknown_name_without_close_match_lists_known_components():
    goal = Goal("reach", ("completely_different",), lambda b: b.mean.sum())
    with pytest.raises(GraphError, match=r"known: \['x'\]"):
        build(goal, drop=("reach",))


def test_interconnection_updating_a_non_input_is_rejected():
    bad = DirectMeasurement("meas", "x", "pos_sensor", 2, updates=["y"])
    with pytest.raises(GraphError, match=r"interconnection 'meas' updates 'y', which is not one of its estimator"):
        build(bad, drop=("meas",))


# ---------------------------------------------------------------------------------------------
# dimensions


def test_interconnection_residual_that_does_not_fit_its_input_dims():
    # x has 2 components, the sensor 3: x - z cannot broadcast.
    bad = FunctionInterconnection("misfit", ("x", "wide"), 2, lambda x, z: x - z, noise=0.1)
    with pytest.raises(GraphError) as info:
        build(Sensor("wide", 3, 0.1), bad)
    msg = str(info.value)
    assert "interconnection 'misfit'" in msg and "'x': 2" in msg and "'wide': 3" in msg and "fails" in msg


def test_interconnection_residual_of_the_wrong_size():
    bad = FunctionInterconnection("too_long", ("x", "pos_sensor"), 3, lambda x, z: x - z, noise=0.1)
    with pytest.raises(GraphError) as info:
        build(bad)
    msg = str(info.value)
    assert "interconnection 'too_long'" in msg and "shape (1, 2), expected (1, 3)" in msg


def test_process_model_of_the_wrong_size():
    est = RecursiveEstimator("y", 3, ([0.0] * 3, [1.0] * 3), Velocity("v", DT, gain=[[1.0, 0.0], [0.0, 1.0]]), 1e-3)
    goal = Goal("gy", ("y",), lambda b: b.mean.sum())
    with pytest.raises(GraphError) as info:
        build(est, goal)
    msg = str(info.value)
    assert "estimator 'y' (dim 3)" in msg and "Velocity" in msg


def test_goal_that_is_not_a_scalar():
    goal = Goal("vector_goal", ("x",), lambda b: b.mean)
    with pytest.raises(GraphError, match=r"goal 'vector_goal' must return a scalar tensor"):
        build(goal)


def test_measurement_of_the_wrong_size_at_step_time():
    world = build()
    with pytest.raises(GraphError) as info:
        world.step({"pos_sensor": [0.1, 0.2, 0.3]}, {"v": [0.0, 0.0]})
    msg = str(info.value)
    assert "sensor 'pos_sensor'" in msg and "expects 2 values, got 3" in msg
    assert world.step_count == 0  # nothing was updated


def test_action_of_the_wrong_size_at_step_time():
    world = build()
    with pytest.raises(GraphError, match=r"action 'v' expects 2 values, got 1"):
        world.step({}, {"v": [1.0]})


# ---------------------------------------------------------------------------------------------
# reach


def test_goal_that_reaches_no_action():
    # y is not driven by an action and reads nothing that is.
    est = RecursiveEstimator("y", 1, ([0.0], [1.0]), process_noise=1e-3)
    goal = Goal("idle", ("y",), lambda b: b.mean.sum())
    with pytest.raises(GraphError) as info:
        build(est, goal)
    msg = str(info.value)
    assert "goal 'idle' reaches no action" in msg and "['y']" in msg
    assert "goal 'reach'" not in msg  # the valid goal is not blamed


def test_action_that_no_goal_reaches():
    with pytest.raises(GraphError) as info:
        build(Action("unused", 1))
    msg = str(info.value)
    assert "action 'unused' is reached by no goal" in msg
    assert "action 'v'" not in msg


def test_a_graph_without_goals_is_an_estimation_only_graph():
    world = Graph().add(
        Action("odometry", 2),
        Sensor("gps", 2, 0.1),
        RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0]), Velocity("odometry", 1.0), process_noise=1e-3),
        DirectMeasurement("fix", "x", "gps", 2),
    ).build()
    assert world.paths == ()
    res = world.step({"gps": [0.5, 0.5]}, {"odometry": [0.1, 0.0]})
    assert res.paths is None and res.goal_costs == {}
    assert float(res.beliefs["x"].mean[0]) > 0.1  # odometry and the fix both moved it


def test_action_reached_only_through_an_interconnection_is_valid():
    ic = FunctionInterconnection("push", ("x", "w"), 2, lambda x, w: x - w, noise=0.5)
    world = build(Action("w", 2), ic)
    assert any(p.action == "w" for p in world.paths)


# ---------------------------------------------------------------------------------------------
# structure


def test_interconnection_with_no_estimator():
    orphan = FunctionInterconnection("orphan", ("pos_sensor", "v"), 2, lambda z, v: z - v, noise=0.1)
    with pytest.raises(GraphError) as info:
        build(orphan)
    msg = str(info.value)
    assert "interconnection 'orphan' connects no estimator" in msg and "'pos_sensor'" in msg


def test_duplicate_names_across_kinds():
    g = Graph().add(*base_components())
    with pytest.raises(GraphError) as info:
        g.add(Sensor("x", 1, 0.1))
    msg = str(info.value)
    assert "duplicate name 'x'" in msg and "RecursiveEstimator already has it" in msg
    with pytest.raises(GraphError, match="duplicate name 'reach'.*Goal"):
        g.add(Goal("reach", ("x",), lambda b: b.mean.sum()))


def test_adding_something_that_is_not_a_component():
    with pytest.raises(GraphError, match="cannot add"):
        Graph().add("x")


def test_unused_sensor_warns():
    with pytest.warns(UserWarning, match="sensor 'spare' feeds no interconnection"):
        build(Sensor("spare", 1, 0.1))


def test_build_does_not_warn_for_a_clean_graph():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        build()


# ---------------------------------------------------------------------------------------------
# step-time input


@pytest.mark.parametrize("bad", [[math.nan, 0.0], [0.0, math.inf], [-math.inf, 1.0]])
def test_non_finite_action_at_step_time(bad):
    world = build()
    before = world.estimators["x"].belief
    with pytest.raises(GraphError) as info:
        world.step({"pos_sensor": [0.0, 0.0]}, {"v": bad})
    msg = str(info.value)
    assert "action 'v' is not finite" in msg and "refusing" in msg
    assert world.estimators["x"].belief is before and world.step_count == 0


def test_unknown_sensor_name_at_step_time():
    world = build()
    with pytest.raises(GraphError) as info:
        world.step({"pos_sensr": [0.0, 0.0]}, {"v": [0.0, 0.0]})
    msg = str(info.value)
    assert "'pos_sensr'" in msg and "did you mean 'pos_sensor'?" in msg
    assert not msg.startswith("'")  # a readable message, not a quoted KeyError repr
    with pytest.raises(KeyError):  # still a KeyError for callers that catch lookups
        world.step({"pos_sensr": None})


def test_unknown_action_name_at_step_time():
    world = build()
    with pytest.raises(GraphError, match=r"'vv'.*did you mean 'v'\?"):
        world.step({}, {"vv": [0.0, 0.0]})


def test_missing_measurement_and_action_are_fine():
    world = build()
    res = world.step({"pos_sensor": None}, {})
    # no measurement, zero action: the belief is the prediction
    assert torch.equal(res.beliefs["x"].mean, torch.zeros(2, dtype=torch.float64))
    assert torch.allclose(torch.diagonal(res.beliefs["x"].cov), torch.full((2,), 1.001, dtype=torch.float64))
