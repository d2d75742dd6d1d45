"""The search environment: seeding, placement, LiDAR geometry, grid sensor, rewards, PettingZoo API."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from wtfg.tasks.planar.grid import GridSpec, seen_cells
from wtfg.tasks.planar.lidar import Lidar
from wtfg.tasks.planar.world import Arena, PlanarWorld
from wtfg.tasks.search.env import GROUND, QUADROTOR, SearchConfig, SearchEnv, sample_layout
from wtfg.tasks.search.layout import max_separated, place_points


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small per-step tensors: a second thread only contends on the shared 2-core machine (DESIGN.md)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _rollout(seed, steps=25):
    env = SearchEnv(SearchConfig())
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = [np.concatenate([obs[QUADROTOR], obs[GROUND]])]
    for _ in range(steps):
        a = {QUADROTOR: rng.uniform(-0.6, 0.6, 2), GROUND: rng.uniform(-0.3, 0.3, 2)}
        obs, *_ = env.step(a)
        out.append(np.concatenate([obs[QUADROTOR], obs[GROUND]]))
    return np.array(out), env


def test_same_seed_same_episode_and_another_seed_another():
    a, ea = _rollout(7)
    b, eb = _rollout(7)
    c, ec = _rollout(8)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ea.layout.targets, eb.layout.targets)
    assert not np.array_equal(ea.layout.targets, ec.layout.targets)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("targets,obstacles", [(5, 0), (10, 0), (5, 4)])
def test_targets_keep_the_separation_and_obstacles_leave_room_to_pass(targets, obstacles):
    c = SearchConfig(targets=targets, obstacles=obstacles)
    for seed in range(30):
        lay = sample_layout(c, np.random.default_rng(seed))
        pts = np.vstack([lay.ground[None], lay.targets])
        d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 9
        assert d.min() >= c.separation - 1e-12
        assert np.all(np.abs(pts) <= 1 - c.target_radius)
        gap = 2 * c.ground_radius  # the robot's diameter fits between any two obstacles, and past the walls
        for k, o in enumerate(lay.obstacles):
            assert np.all(np.abs(o) <= 1 - c.obstacle_radius - gap)
            assert np.linalg.norm(lay.targets - o, axis=1).min() >= c.obstacle_radius + gap + c.target_radius
            others = np.delete(lay.obstacles, k, axis=0)
            if len(others):
                assert np.linalg.norm(others - o, axis=1).min() >= 2 * c.obstacle_radius + gap


def test_impossible_options_get_clear_errors():
    for bad, what in [(dict(targets=0), "--targets must be >= 1"), (dict(obstacles=-1), "--obstacles must be >= 0"),
                      (dict(targets=500), "do not fit"), (dict(dt=0.0), "--dt must be > 0")]:
        with pytest.raises(ValueError, match=what):
            SearchEnv(SearchConfig(**bad))
    assert max_separated(2.0, 0.2) < 500
    with pytest.raises(ValueError, match="could not place"):  # under the packing bound, still too crowded
        place_points(np.random.default_rng(0), 35, -0.5, 0.5, 0.2, restarts=2)


def _ray_hit(o, d, circles, segments, max_range):
    """Analytic first hit of the ray o + s d, s ∈ [0, max_range]: circles (c, r, id) and segments (a, b)."""
    best, who = max_range, -1
    for c, r, ident in circles:
        f = o - c
        if f @ f < r * r:  # the ray starts inside the disc: it is blocked at once
            return 0.0, ident
        b = f @ d
        disc = b * b - (f @ f - r * r)
        if disc < 0:
            continue
        for s in (-b - np.sqrt(disc), -b + np.sqrt(disc)):
            if 0 <= s < best:
                best, who = s, ident
                break
    for a, b in segments:
        e = b - a
        M = np.array([[d[0], -e[0]], [d[1], -e[1]]])
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        s, t = np.linalg.solve(M, a - o)
        if 0 <= t <= 1 and 0 <= s < best:
            best, who = s, -1
    return best, who


def test_lidar_sees_what_geometry_says():
    world = PlanarWorld(Arena(), 0.1)
    circles = [(np.array([0.25, 0.0]), 0.05, 0), (np.array([-0.1, 0.2]), 0.05, 1)]
    for name, (c, r, _) in zip(("t0", "t1"), circles):
        world.add_marker(name, c, r)
    world.add_obstacle((0.0, -0.22), 0.1)
    world.add_robot("me", (0.0, 0.0), 0.1)  # the robot's own disc must not block its rays
    lidar = Lidar(12, 0.3)
    scan = lidar.scan(world, (0.0, 0.0), {"t0": 0, "t1": 1})
    solid = circles + [(np.array([0.0, -0.22]), 0.1, -1)]
    walls = [(np.array(a, float), np.array(b, float)) for a, b in
             [((-1, -1), (1, -1)), ((1, -1), (1, 1)), ((1, 1), (-1, 1)), ((-1, 1), (-1, -1))]]
    for k, ang in enumerate(lidar.angles):
        d, who = _ray_hit(np.zeros(2), np.array([np.cos(ang), np.sin(ang)]), solid, walls, 0.3)
        assert scan.distances[k] == pytest.approx(d, abs=1e-9)
        assert scan.hits[k] == who
    assert scan.hits[0] == 0 and scan.distances[0] == pytest.approx(0.2)  # straight at target 0's rim
    assert scan.hits[9] == -1 and scan.distances[9] == pytest.approx(0.12)  # straight down at the obstacle
    # near a wall: the ray towards it stops at the wall
    scan = lidar.scan(world, (0.85, 0.5), {})
    assert scan.distances[0] == pytest.approx(0.15)


def test_env_lidar_matches_geometry_over_random_poses():
    env = SearchEnv(SearchConfig(targets=8, obstacles=3))
    env.reset(seed=4)
    c = env.config
    circles = [(t, c.target_radius, i) for i, t in enumerate(env.layout.targets)]
    circles += [(o, c.obstacle_radius, -1) for o in env.layout.obstacles]
    walls = [(np.array(a, float), np.array(b, float)) for a, b in
             [((-1, -1), (1, -1)), ((1, -1), (1, 1)), ((1, 1), (-1, 1)), ((-1, 1), (-1, -1))]]
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(60):
        p = rng.uniform(-0.95, 0.95, 2)
        scan = env.lidar.scan(env.world, p, env._marker_ids)
        for k, ang in enumerate(env.lidar.angles):
            d, who = _ray_hit(p, np.array([np.cos(ang), np.sin(ang)]), circles, walls, c.lidar_range)
            assert scan.distances[k] == pytest.approx(d, abs=1e-9)
            assert scan.hits[k] == who
            hits += who >= 0
    assert hits > 0


def test_grid_sensor_sees_the_cells_within_the_radius_and_reads_targets():
    spec = GridSpec(-1, 1, 10)
    centres = spec.centres()
    p = np.array([0.13, -0.42])
    seen = seen_cells(spec, p, 0.5)
    brute = [i for i in range(100) if np.hypot(*(centres[i] - p)) <= 0.5]
    assert np.flatnonzero(seen).tolist() == brute
    env = SearchEnv(SearchConfig(targets=3))
    env.reset(seed=2)
    r = env.readings
    cells = spec.index_of(env.layout.targets)
    for i, cell in enumerate(cells):
        if r["grid_seen"][cell]:
            assert r["grid_values"][cell] == 1.0
        in_view = np.hypot(*(env.layout.targets[i] - env.world.position(QUADROTOR))) <= 0.5
        assert (i in r["sightings"]) == in_view
    free = (r["grid_seen"] > 0) & ~np.isin(np.arange(100), cells)
    assert np.all(r["grid_values"][free] == 0.0)


def test_rewards_collection_termination_and_truncation():
    c = SearchConfig(targets=2, max_steps=300, ground_speed=0.3)
    env = SearchEnv(c)
    env.reset(seed=5)
    order = np.argsort(np.linalg.norm(env.layout.targets - env.layout.ground, axis=1))
    total, events = 0.0, []
    for _ in range(300):
        todo = [i for i in order if not env.collected[i]]
        d = env.layout.targets[todo[0]] - env.world.position(GROUND)
        obs, rew, term, trunc, info = env.step({GROUND: 0.3 * d / np.linalg.norm(d), QUADROTOR: np.zeros(2)})
        total += rew[GROUND]
        assert rew[GROUND] == rew[QUADROTOR]
        if info[GROUND]["collected_now"].any():
            events.append((env.steps, rew[GROUND]))
        if term[GROUND]:
            break
    assert [round(r, 6) for _, r in events] == [9.9, 109.9]
    assert env.collected.all() and env.finished and not trunc[GROUND]
    assert total == pytest.approx(10 * 2 + 100 - 0.1 * env.steps)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    short = SearchEnv(dataclasses.replace(c, max_steps=3))
    short.reset(seed=5)
    for _ in range(3):
        _, _, term, trunc, _ = short.step({})
    assert trunc[GROUND] and not term[GROUND] and short.finished


def test_tsp_potential_shaping_rewards_progress_towards_discovered_targets():
    c = SearchConfig(targets=1, shaping=1.0)
    env = SearchEnv(c)
    env.reset(seed=1)
    env.discovered[:] = True
    env._potential = env._tsp_potential()
    d = env.layout.targets[0] - env.world.position(GROUND)
    _, rew, *_ = env.step({GROUND: 0.3 * d / np.linalg.norm(d)})
    assert rew[GROUND] == pytest.approx(-0.1 + 0.3 * c.dt, abs=1e-3)  # Φ' - Φ = the distance driven


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(SearchEnv(SearchConfig(targets=3, max_steps=40)), num_cycles=50)
