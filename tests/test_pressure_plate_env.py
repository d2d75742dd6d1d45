"""The pressure-plate environment: seeding, the door's geometry, the stage machine on scripted runs, rewards."""

from __future__ import annotations

import numpy as np
import pytest
from wtfg.tasks.pressure_plate.env import QUADROTOR, PressurePlateConfig, PressurePlateEnv
from wtfg.tasks.pressure_plate.layout import on_right
from wtfg.tasks.pressure_plate.stage import HOLD_REWARD, TIME_PENALTY, UNLIMITED


def _towards(p, target, speed=0.5, dt=0.1):
    d = np.asarray(target, dtype=float) - p
    n = float(np.linalg.norm(d))
    return np.zeros(2) if n < 1e-9 else d / n * min(speed, n / dt)


def _pressed(env) -> bool:
    p, c, lay = env.robot_positions(), env.config, env.layout
    return bool(((np.linalg.norm(p - lay.plate_left, axis=1) <= c.plate_radius)
                 | (np.linalg.norm(p - lay.plate_right, axis=1) <= c.plate_radius)).any())


def test_same_seed_same_episode_and_another_seed_another():
    def rollout(seed):
        env = PressurePlateEnv(PressurePlateConfig(max_steps=40))
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = [np.concatenate([obs[a] for a in env.possible_agents] + [[0.0]])]
        while not env.finished:
            acts = {a: rng.uniform(-0.5, 0.5, 2) for a in env.possible_agents}
            obs, rew, *_ = env.step(acts)
            if obs:
                out.append(np.concatenate([obs[a] for a in env.possible_agents] + [[rew[QUADROTOR]]]))
        return np.array(out), env.readings["robot_positions"]

    a, ra = rollout(3)
    b, rb = rollout(3)
    c, _ = rollout(4)
    assert np.array_equal(a, b) and np.array_equal(np.array(ra), np.array(rb))
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_layout_puts_one_plate_in_each_room_the_goal_right_and_the_robots_left():
    env = PressurePlateEnv(PressurePlateConfig(robots=6, obstacles=2))
    for seed in range(20):
        env.reset(seed=seed)
        lay = env.layout
        assert not on_right(lay.plate_left) and on_right(lay.plate_right) and on_right(lay.goal)
        assert not on_right(lay.robots).any() and lay.robots.shape == (6, 2)
        assert np.linalg.norm(lay.goal - lay.plate_right) > env.config.plate_radius + env.config.goal_radius
        d = np.linalg.norm(lay.robots[:, None] - lay.robots[None], axis=2) + np.eye(6)
        assert d.min() >= 2 * env.config.ground_radius


def test_the_door_is_open_exactly_while_a_robot_stands_on_a_plate_and_blocks_otherwise():
    env = PressurePlateEnv(PressurePlateConfig(robots=2, max_steps=400))
    env.reset(seed=5)
    lay, c = env.layout, env.config
    door_target = np.array([0.4, c.door_y])
    history = []

    def step(v0, v1):
        env.step({"robot_0": v0, "robot_1": v1})
        history.append((env.door_open, _pressed(env)))

    # robot 1 pushes against the closed door: it stays in the left room
    for _ in range(40):
        step(np.zeros(2), _towards(env.world.position("robot_1"), door_target))
    assert not on_right(env.world.position("robot_1")) and not env.door_open
    # robot 0 goes onto the left plate: the door opens and robot 1 crosses
    for _ in range(120):
        p0, p1 = env.world.position("robot_0"), env.world.position("robot_1")
        on = np.linalg.norm(p0 - lay.plate_left) <= c.plate_radius
        step(_towards(p0, lay.plate_left), _towards(p1, door_target) if on else np.zeros(2))
        if on_right(env.world.position("robot_1")) and env.world.position("robot_1")[0] > 0.3:
            break
    assert env.door_open and on_right(env.world.position("robot_1"))
    # robot 0 steps off: the door closes, and robot 0 cannot cross
    for _ in range(80):
        step(_towards(env.world.position("robot_0"), door_target), np.zeros(2))
    assert not env.door_open and not on_right(env.world.position("robot_0"))
    opened, pressed = np.array(history).T
    assert np.array_equal(opened, pressed)  # every step: open iff pressed
    assert opened.any() and not opened.all()


def _scripted_solution(env, record):
    """Robot 0 holds the left plate, the others cross; robot 1 holds the right plate; robot 0 crosses;
    all go to the goal (the expert's plan, on true positions)."""
    c, lay = env.config, env.layout
    n = c.robots
    door_in, door_out = np.array([-0.4, c.door_y]), np.array([0.4, c.door_y])
    while not env.finished:
        p = env.robot_positions()
        right = on_right(p)
        v = {}
        for i in range(n):
            if i == 0:
                if env.stages.stage < 1 or not np.linalg.norm(p[1] - lay.plate_right) <= c.plate_radius:
                    target = lay.plate_left if not right[0] else lay.goal
                else:
                    target = (door_in if abs(p[0, 1] - c.door_y) > 0.05 and p[0, 0] < -0.3 else door_out) \
                        if not right[0] else lay.goal
            elif not right[i]:
                target = door_in if abs(p[i, 1] - c.door_y) > 0.05 and p[i, 0] < -0.3 else door_out
            elif i == 1 and not right[0]:
                target = lay.plate_right
            else:
                target = lay.goal
            v[f"robot_{i}"] = _towards(p[i], target)
        _, rew, *_ = env.step(v)
        record.append((env.stages.stage, rew.get(QUADROTOR, 0.0)))


def test_stage_machine_moves_0_1_2_3_in_order_on_a_scripted_solution():
    env = PressurePlateEnv(PressurePlateConfig(robots=3, max_steps=600))
    env.reset(seed=2)
    record = []
    _scripted_solution(env, record)
    stages = [s for s, _ in record]
    assert stages[-1] == 3 and env.stages.stage == 3
    assert all(b - a in (0, 1) for a, b in zip(stages, stages[1:]))  # never skips, never goes back
    first = [stages.index(k) for k in (1, 2, 3)]
    assert first == sorted(first) and np.all(np.array(env.stages.entered_at) == np.array(first) + 1)
    assert env.stages.left_robot == 0
    assert np.linalg.norm(env.robot_positions() - env.layout.goal, axis=1).max() <= env.config.goal_reach


def test_rewards_time_penalty_plate_holding_goal_and_completion():
    env = PressurePlateEnv(PressurePlateConfig(robots=2, max_steps=600))
    env.reset(seed=2)
    _, rew, *_ = env.step({})
    assert rew[QUADROTOR] == pytest.approx(TIME_PENALTY)
    lay = env.layout
    while np.linalg.norm(env.world.position("robot_0") - lay.plate_left) > env.config.plate_radius:
        _, rew, *_ = env.step({"robot_0": _towards(env.world.position("robot_0"), lay.plate_left)})
    assert env.stages.stage == 0 and rew[QUADROTOR] == pytest.approx(TIME_PENALTY + HOLD_REWARD)
    env.reset(seed=2)
    record = []
    _scripted_solution(env, record)
    total = sum(r for _, r in record)
    # every robot reaches the goal once (+10 each), once all together (+20), holding rewards on top
    assert total > 2 * 10 + 20 - 0.01 * len(record)
    assert record[-1][1] >= 20.0


def test_observations_lie_in_their_spaces_and_the_lidar_tells_plates_from_walls():
    env = PressurePlateEnv(PressurePlateConfig(robots=2))
    obs, _ = env.reset(seed=1)
    lay = env.layout
    for a, o in obs.items():
        assert env.observation_space(a).contains(o)
    seen_plate = False
    for _ in range(80):
        p = env.world.position("robot_0")
        obs, *_ = env.step({"robot_0": _towards(p, lay.plate_left + np.array([0.3, 0.0]))})
        ids = obs["robot_0"][8 + env.config.lidar_rays:]
        seen_plate |= bool((ids == 1).any())
        assert set(np.unique(ids)) <= {0.0, 1.0, 2.0}
    assert seen_plate
    assert "plate_left" in env.readings["lidar_plates"][0]
    fix = env.readings["lidar_plates"][0]["plate_left"]
    true = lay.plate_left - env.world.position("robot_0")
    assert np.linalg.norm(fix - true) < 0.1  # the ray's angular bin (30 degrees) bounds the error


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(PressurePlateEnv(PressurePlateConfig(max_steps=30)), num_cycles=40)


@pytest.mark.parametrize("kw, what", [({"robots": 0}, "--robots"), ({"door_width": 0.15}, "--door-width"),
                                      ({"max_steps": 0}, "--max-steps"), ({"sensor_noise": -1.0}, "--sensor-noise"),
                                      ({"robots": 40}, "--robots")])
def test_impossible_options_are_named(kw, what):
    with pytest.raises(ValueError, match=what):
        PressurePlateConfig(**kw).check()


def test_stepping_a_finished_episode_or_a_bad_action_is_an_error():
    env = PressurePlateEnv(PressurePlateConfig(max_steps=1))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="robot_0"):
        env.step({"robot_0": np.array([np.nan, 0.0])})
    env.step({})
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


@pytest.mark.parametrize("hold_steps", [UNLIMITED, 5])
def test_a_robot_parked_on_the_left_plate_earns_what_the_hold_budget_allows(hold_steps):
    env = PressurePlateEnv(PressurePlateConfig(robots=2, max_steps=400, hold_steps=hold_steps))
    env.reset(seed=2)
    lay, total, parked = env.layout, 0.0, 0
    for _ in range(400):
        on = np.linalg.norm(env.world.position("robot_0") - lay.plate_left) <= env.config.plate_radius
        _, rew, term, trunc, _ = env.step({"robot_0": _towards(env.world.position("robot_0"), lay.plate_left)})
        if on:
            parked += 1
            total += rew[QUADROTOR] - TIME_PENALTY
        if term[QUADROTOR] or trunc[QUADROTOR]:
            break
    assert env.stages.stage == 0 and parked > 100  # robot_1 never crosses: the puzzle stays at stage 0
    expected = HOLD_REWARD * (parked if hold_steps == UNLIMITED else hold_steps)
    assert total == pytest.approx(expected, abs=HOLD_REWARD + 1e-9)


def test_a_negative_hold_budget_is_rejected():
    with pytest.raises(ValueError, match="--hold-steps"):
        PressurePlateEnv(PressurePlateConfig(hold_steps=-3))
