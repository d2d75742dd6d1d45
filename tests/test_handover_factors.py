"""Handover factors without the simulator: box distances, grasp regularities, candidates, soft labels."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from wtfg.factors.grasp import GraspLikelihood, GraspPointDistance
from wtfg.factors.obstacles import (
    INACTIVE_DISTANCE,
    SmoothedBoxDistance,
    box_signed_distance,
    smoothed_box_distance,
)
from wtfg.tasks.handover.candidates import CANDIDATE_NAMES, Candidates, arm_candidates, soft_label
from wtfg.tasks.handover.controller import HandoverController
from wtfg.tasks.handover.graph import REAL_PATHS, build_graph
from wtfg.tasks.handover.obstacles import Box, padded_aabbs, sample_obstacles

from wtfg.interconnection import autograd_jacobians

BOX = Box("b", (0.1, -0.05, 0.95), (0.15, 0.03, 0.17))


def _surface_distance_bruteforce(p: np.ndarray, box: Box, n: int = 121) -> float:
    """Nearest point of a fine grid on the box's six faces (exhaustive search; outside points only)."""
    c, s = np.array(box.center), np.array(box.half_size)
    u = np.linspace(-1, 1, n)
    best = np.inf
    for axis, sign in itertools.product(range(3), (-1.0, 1.0)):
        a, b = [k for k in range(3) if k != axis]
        grid = np.zeros((n * n, 3))
        grid[:, axis] = sign
        grid[:, a], grid[:, b] = np.repeat(u, n), np.tile(u, n)
        best = min(best, np.linalg.norm(c + grid * s - p, axis=1).min())
    return best


def test_box_distance_matches_exhaustive_search_outside_and_depth_inside():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, -0.4, 0.6], [0.5, 0.3, 1.3], (40, 3))
    ref = np.array([_surface_distance_bruteforce(p, BOX) for p in pts])
    d = box_signed_distance(torch.tensor(pts), torch.tensor([BOX.center]), torch.tensor([BOX.half_size]))[:, 0]
    outside = BOX.distance(pts) > 0
    assert outside.sum() > 30
    # The grid spacing bounds the exhaustive search's error.
    assert np.abs(d.numpy()[outside] - ref[outside]).max() < 2 * 0.34 / 120
    assert np.allclose(d.numpy()[outside], BOX.distance(pts)[outside], atol=1e-9)
    inside = torch.tensor([BOX.center], dtype=torch.float64) + torch.tensor([[0.0, 0.01, 0.0]], dtype=torch.float64)
    depth = box_signed_distance(inside, torch.tensor([BOX.center]), torch.tensor([BOX.half_size]))
    assert float(depth) == pytest.approx(-(0.03 - 0.01))


def test_smoothed_distance_equals_analytic_away_from_the_surface_and_bounds_it_near_edges():
    boxes, _ = padded_aabbs([BOX])
    b = torch.tensor(boxes.reshape(1, -1))
    sigma = 0.02
    # In front of a face, farther than σ√3 from every edge: the distance is affine over the samples.
    for p in ([0.1, 0.10, 0.95], [0.1, -0.05, 1.25], [0.35, -0.05, 1.0], [0.0, -0.2, 0.9]):
        pt = torch.tensor([p], dtype=torch.float64)
        exact = BOX.distance(np.array([p]))[0]
        assert exact > sigma * np.sqrt(3)
        assert float(smoothed_box_distance(pt, b, sigma)) == pytest.approx(exact, abs=1e-12)
    # Near an edge the distance is convex there: the Gaussian average is an upper bound, and close.
    edge = torch.tensor([[0.1 + 0.15 + 0.01, -0.05 + 0.03 + 0.01, 0.95]], dtype=torch.float64)
    exact = BOX.distance(edge.numpy())[0]
    smooth = float(smoothed_box_distance(edge, b, sigma))
    assert exact < smooth < exact + sigma


def test_inactive_box_slots_are_ignored():
    boxes, mask = padded_aabbs([BOX])
    assert mask.tolist() == [True, False, False, False]
    d = box_signed_distance(torch.zeros(1, 3), torch.tensor(boxes[:, :3]), torch.tensor(boxes[:, 3:]))
    assert torch.all(d[0, 1:] == INACTIVE_DISTANCE)
    with pytest.raises(ValueError, match="at most 4"):
        padded_aabbs([BOX] * 5)
    with pytest.raises(ValueError, match="half sizes must be positive"):
        Box("bad", (0, 0, 0), (0.1, 0.0, 0.1))


def test_sampled_obstacles_are_reproducible_and_ordered():
    a = sample_obstacles(np.random.default_rng(3), 4)
    b = sample_obstacles(np.random.default_rng(3), 4)
    assert a == b and [x.name for x in a] == ["reference", "right", "left", "overhead"]
    with pytest.raises(ValueError, match="1..4"):
        sample_obstacles(np.random.default_rng(0), 5)


def _fd(fn, values, k, h=1e-6):
    cols = []
    for j in range(values[k].shape[1]):
        up = [v.clone() for v in values]
        dn = [v.clone() for v in values]
        up[k][:, j] += h
        dn[k][:, j] -= h
        cols.append((fn(*up) - fn(*dn)) / (2 * h))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_factor_jacobians_match_finite_differences(seed):
    g = torch.Generator().manual_seed(seed)
    dist = GraspPointDistance("d", "d", "e", "o", offset=(0.0, 0.07, 0.0))
    vals = [torch.rand(3, 1, generator=g, dtype=torch.float64), torch.randn(3, 3, generator=g, dtype=torch.float64),
            torch.randn(3, 3, generator=g, dtype=torch.float64)]
    for k, J in enumerate(dist.jacobians(*vals)):
        assert torch.allclose(J, _fd(dist.residual, vals, k), atol=1e-7)
        assert torch.allclose(J, autograd_jacobians(dist.residual, vals, 1)[k], atol=1e-12)
    grasp = GraspLikelihood("p", "p", "d", "u", "f")
    r = [torch.rand(3, 1, generator=g, dtype=torch.float64) for _ in range(4)]
    vals = [r[0], 0.1 * r[1], 2 * r[2] - 1, 10 * r[3]]
    for k, J in enumerate(grasp.jacobians(*vals)):
        assert torch.allclose(J, _fd(grasp.residual, vals, k), atol=1e-7)
    boxes = torch.tensor(padded_aabbs(sample_obstacles(np.random.default_rng(seed), 4))[0].reshape(1, -1)).repeat(3, 1)
    near = SmoothedBoxDistance("o", "o", "e", "b")
    vals = [torch.rand(3, 1, generator=g, dtype=torch.float64),
            torch.tensor([[0.3, 0.2, 1.0], [-0.2, -0.3, 0.9], [0.0, 0.15, 1.1]], dtype=torch.float64), boxes]
    for k, J in enumerate(near.jacobians(*vals)[:2]):
        assert torch.allclose(J, _fd(near.residual, vals, k), atol=1e-6)


def test_grasp_likelihood_reads_distance_grip_and_force():
    f = GraspLikelihood("p", "p", "d", "u", "f")
    t = lambda v: torch.tensor([[float(v)]], dtype=torch.float64)  # noqa: E731
    open_far, closed_at = f.probability(t(0.4), t(-1), t(0)), f.probability(t(0.0), t(1), t(0))
    pressed = f.probability(t(0.4), t(-1), t(30))
    assert float(open_far) < 0.01 < 0.5 < float(closed_at) and float(pressed) > 0.99


def _graph_step(receiver_holds: bool = False):
    """One step of the handover graph on hand-made measurements (no simulator)."""
    graph = build_graph().build()
    boxes, _ = padded_aabbs([Box("reference", (0.0, 0.0, 0.98), (0.14, 0.03, 0.18))])
    z = {"object_pos": [0.0, -0.3, 0.82], "obstacles": boxes.reshape(-1), "ee_pos_g": [0.0, -0.16, 1.01],
         "ee_pos_r": [0.0, 0.16, 1.01], "grip_force_g": [0.0], "grip_force_r": [30.0 if receiver_holds else 0.0]}
    for _ in range(3):
        result = graph.step(z)
    return graph, result


def test_candidates_nullspace_is_orthogonal_to_the_steepest_and_mask_follows_availability():
    _, result = _graph_step()
    for arm in REAL_PATHS:
        c = arm_candidates(result, arm)
        assert c.directions.shape == (7, 3) and c.valid.shape == (7,)
        assert c.steepest is not None and bool(c.valid[c.steepest])
        g = c.gradients[c.steepest]
        assert torch.allclose(c.directions[3:] @ g, torch.zeros(4, dtype=torch.float64), atol=1e-12)
        assert torch.allclose(c.directions[c.valid].norm(dim=1), torch.ones(int(c.valid.sum()), dtype=torch.float64))
        # Real candidates are descent directions of their (gated) path.
        for k in range(3):
            if c.valid[k]:
                assert float(c.directions[k] @ c.gradients[k]) < 0
    # Once the receiver holds the object the giver's grasp goal is unavailable: its path is masked.
    _, held = _graph_step(receiver_holds=True)
    assert held.goal_available["giver_grasp"] is False
    giver = arm_candidates(held, "giver")
    assert not bool(giver.valid[0]) and giver.steepest != 0


def test_masked_candidates_are_never_executed():
    _, result = _graph_step(receiver_holds=True)
    c = arm_candidates(result, "giver")
    ctrl = HandoverController()
    with pytest.raises(ValueError, match="masked invalid"):
        ctrl.displacement(c, 0)
    assert torch.isfinite(ctrl.displacement(c, c.steepest)).all()


def test_soft_labels_reconstruct_directions_in_the_candidates_cone():
    d = torch.nn.functional.normalize(torch.randn(7, 3, generator=torch.Generator().manual_seed(0),
                                                  dtype=torch.float64), dim=1)
    valid = torch.tensor([True, False, True, True, True, True, True])
    c = Candidates("giver", d * valid.unsqueeze(1), valid, torch.ones(7, dtype=torch.float64), torch.zeros(3, 3), 0)
    v = (0.3 * d[0] + 0.7 * d[3]).numpy()
    lab = soft_label(c, v)
    assert lab.residual < 1e-9 and lab.weights[1] == 0 and lab.label.sum() == pytest.approx(1.0)
    assert np.allclose(lab.weights @ (d * valid.unsqueeze(1)).numpy(), v / np.linalg.norm(v), atol=1e-9)
    assert soft_label(c, np.zeros(3)) is None
    assert len(CANDIDATE_NAMES) == 7


def test_vanished_gradients_give_no_steepest_and_a_zero_command():
    from wtfg.graph import StepResult
    from wtfg.paths import PathGradients

    graph, result = _graph_step()
    zero = tuple(torch.zeros_like(g) for g in result.paths.gradients)
    zeros = PathGradients(graph.paths, zero, result.paths.available)
    flat = StepResult(result.step, result.beliefs, result.goal_costs, result.goal_available, zeros)
    for arm in REAL_PATHS:
        c = arm_candidates(flat, arm)
        assert c.steepest is None and not bool(c.valid.any())
        assert torch.equal(HandoverController().displacement(c, c.steepest), torch.zeros(3, dtype=torch.float64))


def test_conditions_vary_one_factor_outside_the_training_support():
    from wtfg.tasks.handover.conditions import CONDITIONS, sample_scenario
    from wtfg.tasks.handover.layout import OBJECT_REFERENCE

    for seed in range(20):
        ref = sample_scenario(np.random.default_rng(seed))
        wall = ref.obstacles[0]
        assert abs(wall.center[0]) <= 0.03 and 0.10 <= wall.half_size[0] <= 0.16 and ref.object_kind == "hammer"
        dx, dy = ref.object_xy[0] - OBJECT_REFERENCE[0], ref.object_xy[1] - OBJECT_REFERENCE[1]
        assert abs(dx) <= 0.1 and abs(dy) <= 0.05
        for c in CONDITIONS:
            s = sample_scenario(np.random.default_rng(seed), c)
            w = s.obstacles[0]
            changed = {
                "yaw": s.yaw_offsets != (0.0, 0.0),
                "shift": abs(w.center[0]) > 0.05,
                "size": w.half_size[0] > 0.17,
                "x": abs(s.object_xy[0] - OBJECT_REFERENCE[0]) > 0.1,
                "y": abs(s.object_xy[1] - OBJECT_REFERENCE[1]) > 0.05,
                "object": s.object_kind != "hammer",
            }
            expected = {"in_distribution": set(), "robot_yaw": {"yaw"}, "obstacle_shift": {"shift"},
                        "obstacle_large": {"size"}, "object_x": {"x"}, "object_y": {"y"}}.get(c, {"object"})
            assert {k for k, v in changed.items() if v} == expected, (c, seed)
            assert all(abs(v) <= 0.5 for v in s.yaw_offsets)
    with pytest.raises(ValueError, match="unknown handover condition"):
        sample_scenario(np.random.default_rng(0), "mars")
