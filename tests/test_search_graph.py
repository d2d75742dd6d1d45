"""The search graph: assembled from the shared sub-builders, its factors, estimation and gradient paths."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from wtfg.factors.occupancy import GridCell, MaskedGridObservation, bernoulli_entropy, expected_map_entropy
from wtfg.tasks.planar import builders
from wtfg.tasks.search.driver import SearchDriver
from wtfg.tasks.search.env import SearchConfig, SearchEnv
from wtfg.tasks.search.graph import build_search_graph

from wtfg import Graph, RecursiveEstimator

BUILDERS = ("add_localisation", "add_occupancy_mapping", "add_cross_robot_targets", "add_abs2rel_framing",
            "add_lidar_fixes", "add_fixed_distance_goals")


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small per-step tensors: a second thread only contends on the shared 2-core machine (DESIGN.md)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_search_graph_is_assembled_from_the_shared_sub_builders(monkeypatch):
    made: dict[str, list[set[str]]] = {b: [] for b in BUILDERS}
    for b in BUILDERS:
        real = getattr(builders, b)

        def spy(graph, *args, _real=real, _name=b, **kw):
            before = set(graph._components)
            out = _real(graph, *args, **kw)
            made[_name].append(set(graph._components) - before)
            return out

        monkeypatch.setattr(builders, b, spy)
    graph, names = build_search_graph(SearchConfig(targets=3))
    assert [len(made[b]) for b in BUILDERS] == [2, 1, 1, 1, 1, 1]  # localisation: quadrotor and ground robot
    by_builders = set().union(*(s for calls in made.values() for s in calls))
    rest = set(graph._components) - by_builders
    assert rest == {"collected", "collected_record", "collected_fix"}  # the only search-specific components
    assert set(names.relatives) <= made["add_abs2rel_framing"][0]
    assert set(names.goals) == made["add_fixed_distance_goals"][0]
    assert {"drone", "drone_position", "drone_position_fix", "drone_velocity"} == made["add_localisation"][0]


def test_sub_builders_compose_a_different_team_with_other_names_and_bounds():
    """What the pressure-plate graph needs: two ground robots, another arena and grid, its own prefixes."""
    g = Graph()
    builders.add_localisation(g, "quad", action="quad_v", sensor="quad_gps", dt=0.05, speed=1.0, sensor_std=0.02)
    builders.add_occupancy_mapping(g, position="quad", action="quad_v", dt=0.05, low=-2.0, high=2.0, size=8,
                                   reach=1.0, prefix="pp_map", goal="explore")
    builders.add_cross_robot_targets(g, ["plate_l", "plate_r"], observer="quad", sighting_std=0.02)
    for r in ("r0", "r1"):
        builders.add_localisation(g, r, action=f"{r}_v", sensor=f"{r}_gps", dt=0.05, speed=0.5, sensor_std=0.01)
        rel = builders.add_abs2rel_framing(g, ["plate_l", "plate_r"], robot=r, action=f"{r}_v", dt=0.05,
                                           prefix=f"{r}_rel")
        builders.add_lidar_fixes(g, rel, std=0.05, prefix=f"{r}_lidar")
        builders.add_fixed_distance_goals(g, rel, prefix=f"{r}_reach")
    world = g.build()
    assert {"quad_v", "r0_v", "r1_v"} == set(world.actions)
    assert {p.goal for p in world.paths} == {"explore", "r0_reach_plate_l", "r0_reach_plate_r",
                                              "r1_reach_plate_l", "r1_reach_plate_r"}
    assert sum(1 for n in world.estimators if n.startswith("pp_map_occupancy_")) == 3  # 64 cells in bands of 25


def test_obstacles_enter_as_new_pairs_without_changing_the_rest():
    base, _ = build_search_graph(SearchConfig(targets=3))
    more, names = build_search_graph(SearchConfig(targets=3, obstacles=2))
    for n, c in base._components.items():
        assert n in more
        assert type(more[n]) is type(c)
        if isinstance(c, RecursiveEstimator):
            e = more[n]
            assert (e.dim, type(e.process)) == (c.dim, type(c.process))
            assert torch.equal(e.prior.mean, c.prior.mean) and torch.equal(e.Q, c.Q)
    new = set(more._components) - set(base._components)
    assert {"obstacle_0", "rel_obstacle_0", "keep_clear_obstacle_0", "obstacle_1_sighting"} <= new
    old_paths = {p.trace for p in base.build().paths}
    new_paths = {p.trace for p in more.build().paths}
    assert old_paths < new_paths
    assert all("obstacle" in "".join(t) for t in new_paths - old_paths)
    assert names.clearance_goals == ("keep_clear_obstacle_0", "keep_clear_obstacle_1")


def _fd(fn, values, slot, eps=1e-6):
    base = fn(*values)
    cols = []
    for j in range(values[slot].shape[1]):
        up = [v.clone() for v in values]
        up[slot][0, j] += eps
        dn = [v.clone() for v in values]
        dn[slot][0, j] -= eps
        cols.append((fn(*up) - fn(*dn))[0] / (2 * eps))
    return torch.stack(cols, 1).reshape(1, base.shape[1], -1)


def test_occupancy_factors_jacobians_three_ways():
    import gtsam

    rng = np.random.default_rng(0)
    cell = GridCell("c", "cell", "pos", low=-1.0, size=0.2)
    vals = [torch.tensor(rng.normal(size=(1, 2))), torch.tensor(rng.normal(size=(1, 3)))]
    grid = MaskedGridObservation("g", "occ", "seen", "values", 4, start=3)
    m = torch.zeros(1, 10, dtype=torch.float64)
    m[0, [3, 5, 6]] = 1.0
    gvals = [torch.tensor(rng.uniform(size=(1, 4))), m, torch.tensor(rng.integers(0, 2, (1, 10)).astype(float))]
    for ic, values in ((cell, vals), (grid, gvals)):
        analytic = ic.jacobians(*values)
        auto = super(type(ic), ic).jacobians(*values)  # the base class's autograd Jacobians
        for k in range(len(values)):
            torch.testing.assert_close(analytic[k], auto[k])
            torch.testing.assert_close(analytic[k], _fd(ic.residual, values, k), atol=1e-6, rtol=1e-6)
    # GTSAM: the native grid factor has the custom factor's whitened error and Jacobian
    from wtfg.interconnection import folded_noise

    cov = folded_noise(grid, 0, gvals, [None, torch.zeros(10, 10, dtype=torch.float64),
                                        0.01 * torch.eye(10, dtype=torch.float64)])
    native = grid.gtsam_factor(0, 0, gvals, gtsam.noiseModel.Gaussian.Covariance(cov.numpy()))
    x = rng.uniform(size=4)
    v = gtsam.Values()
    v.insert(0, x)
    r = grid.residual(torch.tensor(x).reshape(1, 4), *gvals[1:])[0].numpy()
    assert native.error(v) == pytest.approx(0.5 * r @ np.linalg.solve(cov.numpy(), r), rel=1e-9)
    lin = native.linearize(v)
    A, b = lin.jacobian()
    L = np.linalg.cholesky(np.linalg.inv(cov.numpy()))  # whitening of the custom factor
    J = grid.jacobians(torch.tensor(x).reshape(1, 4), *gvals[1:])[0][0].numpy()
    np.testing.assert_allclose(A.T @ A, (L.T @ J).T @ (L.T @ J), atol=1e-9)
    np.testing.assert_allclose(A.T @ b, -(L.T @ J).T @ (L.T @ r), atol=1e-9)


def test_map_entropy_goal_pulls_towards_unexplored_cells():
    from wtfg.factors.occupancy import cell_centres

    centres = cell_centres(10)
    occ = torch.full((100,), 1e-6, dtype=torch.float64)
    occ[99] = 0.5  # one unexplored cell, top right, centre (9.5, 9.5)
    c = torch.tensor([2.0, 3.0], dtype=torch.float64, requires_grad=True)
    expected_map_entropy(occ, c, centres, 2.5).backward()
    direction = -c.grad / c.grad.norm()
    to_cell = torch.tensor([7.5, 6.5], dtype=torch.float64)
    assert float(direction @ (to_cell / to_cell.norm())) > 0.999
    assert float(bernoulli_entropy(torch.tensor(0.5))) == pytest.approx(np.log(2))


def test_path_gradients_sum_to_the_full_gradient_on_the_search_graph():
    env = SearchConfig(targets=3)
    graph, names = build_search_graph(env)
    world = graph.build()
    driver = SearchDriver(SearchEnv(env), names)
    frame = driver.reset(3)
    rng = np.random.default_rng(0)
    for _ in range(25):
        result = world.step(frame.measurements, frame.actions)
        frame = driver.step({names.drone_action: rng.uniform(-0.6, 0.6, 2),
                             names.ground_action: rng.uniform(-0.3, 0.3, 2)})
    totals = world.total_gradients()
    for (goal, action), full in totals.items():
        if not result.goal_available[goal]:
            continue
        torch.testing.assert_close(result.paths.goal_total(goal, action), full, atol=1e-9, rtol=1e-7)
    assert float(totals[(names.map_goal, names.drone_action)].norm()) > 0


def test_relative_estimates_converge_to_truth_once_seen_and_map_entropy_falls(search_episode):
    """Tolerance: 3 cm (sighting and position noise 1 cm each) from 5 steps after the first sighting."""
    tr = search_episode("max-grad", 2, SearchConfig(targets=3, max_steps=120))
    names = build_search_graph(SearchConfig(targets=3))[1]
    disc = np.array([f.ground_truth["discovered"] for f in tr.frames])
    coll = np.array([f.ground_truth["collected"] for f in tr.frames])
    checked = 0
    for i, rel in enumerate(names.relatives):
        first = int(np.argmax(disc[:, i])) if disc[:, i].any() else None
        assert first is not None, f"target {i} never seen"
        for f, r in zip(tr.frames[first + 5:], tr.results[first + 5:]):
            if f.ground_truth["collected"][i]:
                break
            truth = f.ground_truth["targets"][i] - f.ground_truth["ground_robot"]
            assert np.linalg.norm(r.beliefs[rel].mean.numpy() - truth) < 0.03
            checked += 1
    assert checked > 20
    occupancy = [sum(float(bernoulli_entropy(r.beliefs[b].mean).sum()) for b in r.beliefs if b.startswith("map_occ"))
                 for r in tr.results]
    assert occupancy[0] < 100 * np.log(2)
    assert occupancy[40] < 0.6 * occupancy[0] and occupancy[-1] < 0.25 * occupancy[0]
    # it grows only where a collected target's cell turns from occupied to free (passing p = ½)
    assert np.diff(occupancy).max() < 3 * np.log(2)
    assert tr.map_entropy[-1] < 0.3 * tr.map_entropy[0]
    assert coll[-1].all() and tr.metrics.found == 3


def test_same_seed_same_episode_through_the_graph(search_episode):
    env = SearchConfig(targets=2, max_steps=40)
    a, b = search_episode("aicon", 11, env), search_episode("aicon", 11, env)
    np.testing.assert_array_equal(a.ground, b.ground)
    np.testing.assert_array_equal(a.quadrotor, b.quadrotor)
    assert a.map_entropy == b.map_entropy and a.metrics == b.metrics
    c = search_episode("aicon", 12, dataclasses.replace(env))
    assert not np.array_equal(a.ground, c.ground)


def test_the_process_noise_options_reach_their_estimators():
    from wtfg.tasks.search.config import GraphConfig

    cfg = GraphConfig(drone_process_std=0.003, ground_process_std=0.004, relative_process_std=0.02)
    g, names = build_search_graph(SearchConfig(targets=2), cfg)
    assert g[names.drone].process_noise == pytest.approx(0.003**2)
    assert g[names.ground].process_noise == pytest.approx(0.004**2)
    assert all(g[r].process_noise == pytest.approx(0.02**2) for r in names.relatives)


def test_lidar_bias_in_the_bearing_frame_has_its_own_stds_along_and_across_the_line_of_sight():
    from wtfg.factors import BiasedMeasurement
    from wtfg.tasks.search.graph import GraphConfig

    from wtfg.components import Sensor

    env = SearchConfig(targets=2)
    graph, names = build_search_graph(env, GraphConfig(lidar_std=0.005, lidar_bias_std=0.02,
                                                       lidar_bias_radial_std=0.006))
    t = names.targets[0]
    bias = graph.of_kind(RecursiveEstimator)[f"lidar_{t}_bias"]
    mean, cov = bias.prior.numpy()
    np.testing.assert_array_equal(mean, [0.0, 0.0])
    np.testing.assert_allclose(cov, np.diag([0.006**2, 0.02**2]), rtol=1e-12)
    fix = [ic for ic in graph.of_kind(BiasedMeasurement).values() if f"lidar_{t}" in ic.inputs][0]
    assert fix.frame == "reading"
    assert graph.of_kind(Sensor)[f"lidar_{t}"].cov.numpy()[0, 0] == pytest.approx(0.005**2)
    # a bias straight across the line of sight (the ray's: a reading along +x) moves the reading sideways
    zero = torch.zeros(1, 2, dtype=torch.float64)
    b = torch.tensor([[0.0, 0.01]], dtype=torch.float64)
    z = torch.tensor([[0.2, 0.0]], dtype=torch.float64)
    assert torch.allclose(fix.residual(zero, b, z), torch.tensor([[-0.2, 0.01]], dtype=torch.float64))
    # ... and the state's bearing plays no part: the fix is linear in it, regular at the origin
    J_x = fix.jacobians(zero, b, z)[0]
    assert torch.equal(J_x, torch.eye(2, dtype=torch.float64).expand(1, 2, 2))
    isotropic, _ = build_search_graph(env, GraphConfig(lidar_std=0.005, lidar_bias_std=0.02))
    assert [ic for ic in isotropic.of_kind(BiasedMeasurement).values()][0].frame == "world"
    # the known mean along the line of sight: a fix 5 mm beyond the centre reads as no error
    offset, _ = build_search_graph(env, GraphConfig(lidar_std=0.005, lidar_bias_std=0.02, lidar_bias_radial_std=0.006,
                                                    lidar_radial_offset=0.005))
    fix = [ic for ic in offset.of_kind(BiasedMeasurement).values() if f"lidar_{t}" in ic.inputs][0]
    x = torch.tensor([[0.2, 0.0]], dtype=torch.float64)
    assert torch.allclose(fix.residual(x, zero, torch.tensor([[0.205, 0.0]], dtype=torch.float64)), zero)
    with pytest.raises(ValueError, match="bearing frame"):
        build_search_graph(env, GraphConfig(lidar_bias_std=0.02, lidar_radial_offset=0.005))


def test_beam_range_reads_the_envs_lidar_fixes_exactly_at_the_true_position():
    """The env's own ray-cast (pymunk) as the reference: on every LiDAR fix of a drive past the targets the
    beam range's residual at the true relative position is zero, while the fix as a 2-D position is off by
    centimetres across the beam."""
    from wtfg.factors import BeamRange
    from wtfg.tasks.search.env import GROUND, QUADROTOR, SearchEnv

    env = SearchEnv(SearchConfig(targets=5))
    env.reset(seed=3)
    c = env.config
    beam = BeamRange("beam", "x", "z", c.target_radius)
    residuals, position_errors = [], []
    for _ in range(120):
        ground = env.world.position(GROUND)
        for i, z in env._readings["lidar_targets"].items():
            rel = env.layout.targets[i] - ground
            e = z / np.linalg.norm(z)
            if abs(rel @ np.array([-e[1], e[0]])) < 0.9 * c.target_radius:  # the factor's exact region
                x, zt = (torch.tensor(v[None], dtype=torch.float64) for v in (rel, z))
                residuals.append(float(beam.residual(x, zt)[0, 0]))
                position_errors.append(float(np.linalg.norm(z - rel)))
        left = [t for k, t in enumerate(env.layout.targets) if not env.collected[k]]
        if not left:
            break
        d = min(left, key=lambda t: np.linalg.norm(t - ground)) - ground
        env.advance({GROUND: 0.3 * d / np.linalg.norm(d), QUADROTOR: np.zeros(2)})
    assert len(residuals) > 20
    assert max(abs(r) for r in residuals) < 1e-9
    assert max(position_errors) > 0.01
