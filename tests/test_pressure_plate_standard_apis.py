"""The pressure plate's environments are the standard types and pass the standard checkers.

``PressurePlateEnv``: PettingZoo's ``parallel_api_test``, a global ``state()`` in ``state_space``,
infos of fixed-shape arrays under string keys, and TorchRL's ``PettingZooWrapper`` +
``check_env_specs``. ``PressurePlateDirectEnv``: a ``gymnasium.Env`` that passes
``gymnasium.utils.env_checker.check_env``.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

pytest.importorskip("pymunk")
gymnasium = pytest.importorskip("gymnasium")

from wtfg.tasks.pressure_plate.env import PLATES, QUADROTOR, PressurePlateConfig, PressurePlateEnv  # noqa: E402
from wtfg.tasks.pressure_plate.expert import assign  # noqa: E402
from wtfg.tasks.pressure_plate.graph import DOOR, GOAL, PLATE_LEFT, PLATE_RIGHT  # noqa: E402
from wtfg.tasks.pressure_plate.stage import STAGES, UNLIMITED  # noqa: E402
from wtfg.tasks.pressure_plate.training import PressurePlateDirectEnv  # noqa: E402

SMALL = PressurePlateConfig(robots=3, obstacles=2, max_steps=40)

# The only complaint check_env may make: the observation box declares no bounds (positions,
# velocities and LiDAR ranges have none worth declaring), and check_env warns about every infinite
# Box bound. Anything else it warns about fails the test.
INFINITE_BOUND = ("minimum value is -infinity", "maximum value is infinity")


def _oracle(env: PressurePlateEnv) -> dict:
    """The E.3 rule (:func:`assign`) on the true state, each robot straight at its target (the door by
    a waypoint in front of the gap, then one past it); the quadrotor stays put."""
    c, lay = env.config, env.layout
    p = env.robot_positions()
    pressing = (np.linalg.norm(p - lay.plate_left, axis=1) <= c.plate_radius) | (
        np.linalg.norm(p - lay.plate_right, axis=1) <= c.plate_radius)
    acts = {QUADROTOR: np.zeros(2)}
    for i, (agent, k) in enumerate(zip(env.robot_agents, assign(p, lay.plate_left, lay.plate_right, pressing))):
        if k == DOOR:
            before_gap = abs(p[i, 1] - c.door_y) > 0.05 and p[i, 0] < -0.3
            target = np.array([-0.4 if before_gap else 0.4, c.door_y])
        else:
            target = {PLATE_LEFT: lay.plate_left, PLATE_RIGHT: lay.plate_right, GOAL: lay.goal}[int(k)]
        d = target - p[i]
        n = float(np.linalg.norm(d))
        acts[agent] = np.zeros(2) if n < 1e-9 else d / n * min(c.ground_speed, n / c.dt)
    return acts


def test_pressure_plate_env_passes_the_parallel_api_test():
    from pettingzoo.test import parallel_api_test

    env = PressurePlateEnv(SMALL)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", module="pettingzoo")  # its complaints are warnings: make them fail
        parallel_api_test(env, num_cycles=SMALL.max_steps + 5)  # past max_steps: the episode ends in the test


def test_state_lies_in_state_space_and_holds_the_observations_and_the_true_world():
    env = PressurePlateEnv(dataclasses.replace(SMALL, max_steps=300))
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    space, c = env.state_space, env.config
    assert isinstance(space, gymnasium.spaces.Box) and space.dtype == np.float32
    N, K = c.robots, c.obstacles
    O = sum(env.observation_space(a).shape[0] for a in env.possible_agents)
    assert O == N * (8 + 2 * c.lidar_rays) + 4 + 2 * N + 5 + c.grid**2
    assert space.shape == (env.state_size(),) == (O + 4 + 3 + 2 + (STAGES + 1) + N + 1 + N + 1 + 2 * K + 1,)
    obs, _ = env.reset(seed=2)
    seen_stages, seen_left_robot, seen_right_pressed = set(), False, False
    while True:
        s = env.state()
        assert s.shape == space.shape and s.dtype == np.float32 and s in space
        assert np.array_equal(s[:O], np.concatenate([obs[a] for a in env.possible_agents]))
        lay, sm = env.layout, env.stages
        world = s[O:]
        np.testing.assert_allclose(world[:4], np.concatenate([lay.plate_left, lay.plate_right]), rtol=1e-6)
        assert world[4:7].tolist() == [0.0, c.door_y, float(env.door_open)]
        np.testing.assert_allclose(world[7:9], lay.goal, rtol=1e-6)
        stage, rest = world[9:9 + STAGES + 1], world[9 + STAGES + 1:]
        assert stage.tolist() == np.eye(STAGES + 1)[sm.stage].tolist()
        left_robot, right_pressed, reached, budget = rest[:N], rest[N], rest[N + 1:2 * N + 1], rest[2 * N + 1]
        assert left_robot.tolist() == ([0.0] * N if sm.left_robot is None else np.eye(N)[sm.left_robot].tolist())
        assert right_pressed == float(sm._right_pressed) and reached.tolist() == env.reached.tolist()
        # held counts the steps the stage's plate was pressed, also past the budget: the share stops at 0
        assert budget == pytest.approx(0.0 if sm.stage >= 2 else max(0.0, 1.0 - env.held[sm.stage] / c.hold_steps))
        np.testing.assert_allclose(rest[2 * N + 2:-1], lay.obstacles.ravel(), rtol=1e-6)
        assert rest[-1] == pytest.approx(env.steps / c.max_steps)
        seen_stages.add(sm.stage)
        seen_left_robot |= sm.left_robot is not None
        seen_right_pressed |= bool(right_pressed)
        if env.finished:
            break
        obs, *_ = env.step(_oracle(env))
    assert seen_stages == {0, 1, 2, 3} and seen_left_robot and seen_right_pressed  # every part of it moved
    assert env.state() is not env.state()  # defined at the end too, a fresh array each call
    unlimited = PressurePlateEnv(dataclasses.replace(SMALL, hold_steps=UNLIMITED))
    unlimited.reset(seed=0)
    assert unlimited.state()[-2 * K - 2] == 1.0  # the unlimited budget never runs out


def test_reading_the_state_and_infos_changes_nothing_and_the_seeded_episode_repeats():
    def rollout(read: bool):
        env = PressurePlateEnv(SMALL)
        obs, _ = env.reset(seed=3)
        rng, out = np.random.default_rng(0), [np.concatenate(list(obs.values()))]  # one vector per step
        while not env.finished:
            if read:
                env.state()
            obs, rew, term, trunc, _ = env.step({a: rng.uniform(-1, 1, 2) for a in env.possible_agents})
            out.append(np.concatenate([*obs.values(), list(rew.values()), list(term.values()), list(trunc.values())]))
        return out, env.state()

    (a, sa), (b, sb) = rollout(True), rollout(False)
    assert len(a) == len(b) == SMALL.max_steps + 1 and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert np.array_equal(sa, sb)


def test_infos_are_fixed_shape_arrays_under_string_keys_and_no_agent_leaves_early():
    env = PressurePlateEnv(dataclasses.replace(SMALL, max_steps=300))
    _, infos = env.reset(seed=2)
    c = env.config
    G2, K = c.grid**2, c.obstacles
    shapes = {a: {k: np.shape(v) for k, v in infos[a].items()} for a in env.possible_agents}
    for a in env.robot_agents:
        assert shapes[a] == {"stage": (), "position": (2,), "lidar_plates": (2, 2), "lidar_plates_mask": (2,)}
    assert shapes[QUADROTOR] == {"stage": (), "drone_position": (2,), "grid_seen": (G2,), "grid_values": (G2,),
                                 "plate_sightings": (2, 2), "plate_sightings_mask": (2,),
                                 "obstacle_sightings": (K, 2), "obstacle_sightings_mask": (K,),
                                 "door_sighting": (2,), "goal_sighting": (2,), "door_open": ()}
    split_steps = 0
    while True:
        assert env.finished or env.agents == env.possible_agents
        for a in env.possible_agents:
            info = infos[a]
            assert {k: np.shape(v) for k, v in info.items()} == shapes[a]
            assert all(isinstance(k, str) and isinstance(v, np.ndarray) for k, v in info.items())
            assert info["stage"] == env.stages.stage
        r = env.readings  # the same readings as the env's dicts and lists
        q = infos[QUADROTOR]
        for key, names in (("plate_sightings", PLATES), ("obstacle_sightings", range(K))):
            mask = q[f"{key}_mask"]
            assert mask.dtype == bool and [n for n, m in zip(names, mask) if m] == list(r[key])
            for i, n in enumerate(names):
                assert np.array_equal(q[key][i], r[key][n]) if mask[i] else not q[key][i].any()
        for k in ("drone_position", "grid_seen", "grid_values", "door_sighting", "goal_sighting", "door_open"):
            assert np.array_equal(q[k], r[k])
        for a, p, fixes in zip(env.robot_agents, r["robot_positions"], r["lidar_plates"]):
            info = infos[a]
            assert np.array_equal(info["position"], p)
            assert [n for n, m in zip(PLATES, info["lidar_plates_mask"]) if m] == list(fixes)
            for i, n in enumerate(PLATES):
                fix = info["lidar_plates"][i]
                assert np.array_equal(fix, fixes[n]) if n in fixes else not fix.any()
        if env.finished:
            break
        _, rewards, terms, truncs, infos = env.step(_oracle(env))
        at_goal = np.linalg.norm(env.robot_positions() - env.layout.goal, axis=1) <= c.goal_reach
        split_steps += bool(at_goal.any() and not at_goal.all())
        # every agent in every dict of every step, the last one included: none finishes before the others
        assert set(rewards) == set(terms) == set(truncs) == set(infos) == set(env.possible_agents)
        assert len(set(terms.values())) == len(set(truncs.values())) == 1
    assert env.stages.stage == 3 and split_steps > 20  # robots waited at the goal while the others came, as agents


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested")  # it pins pettingzoo 1.24.3 in its CI
@pytest.mark.parametrize("obstacles", [0, 2])  # no obstacles (the default): zero-row obstacle arrays
def test_torchrl_pettingzoo_wrapper_wraps_it_and_check_env_specs_passes(obstacles):
    pytest.importorskip("torchrl")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PressurePlateEnv(dataclasses.replace(SMALL, obstacles=obstacles, max_steps=12))
    # The options for N ground robots and a quadrotor:
    # * group_map=None: the default for a parallel env groups the agents named ``name_<int>``, so
    #   ``robot_0 … robot_{N-1}`` form one group ``robot`` (same observation, action and info shapes:
    #   stacked along an agent dimension, one network shared across robots) and ``quadrotor`` is its
    #   own group (its observation and infos differ in shape from the robots' and could not be stacked).
    # * use_mask=False: no agent leaves the episode early. A robot at the goal stays an agent until
    #   the episode ends (test_infos_..._no_agent_leaves_early), and all agents terminate or are
    #   truncated on the same step, so no agent is ever absent from a step's dicts (the mask is for
    #   agents that drop out; the wrapper raises on an absent agent without it).
    # * categorical_actions: only applies to discrete action spaces; every action is a velocity Box.
    # * return_state=True: the global state() for a centralised critic, its spec from state_space.
    w = PettingZooWrapper(env, return_state=True, group_map=None, use_mask=False, seed=0)
    assert w.group_map == {"robot": env.robot_agents, QUADROTOR: [QUADROTOR]}
    assert w.observation_spec["state"].shape == env.state_space.shape
    check_env_specs(w, seed=0)
    td = w.rollout(20, break_when_any_done=False)  # over an episode end (12 steps) and the reset after it
    assert td["next", "done"].squeeze(-1).nonzero().flatten().tolist() == [11]
    N, G2 = SMALL.robots, SMALL.grid**2
    assert td["next", "robot", "observation"].shape == (20, N, 8 + 2 * SMALL.lidar_rays)
    assert td["next", "robot", "info", "lidar_plates"].shape == (20, N, 2, 2)
    assert td["next", "robot", "info", "stage"].shape == (20, N)
    assert td["next", QUADROTOR, "info", "grid_values"].shape == (20, 1, G2)
    assert td["next", QUADROTOR, "info", "obstacle_sightings"].shape == (20, 1, obstacles, 2)
    assert td["next", "state"].shape == (20, env.state_size())


def _check(env) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)  # no rendering (render_mode None): nothing to check there
    other = [str(w.message) for w in caught if not any(s in str(w.message) for s in INFINITE_BOUND)]
    assert other == [], other


def test_direct_env_is_a_gymnasium_env_and_passes_check_env():
    direct = PressurePlateDirectEnv(robots=(2, 3), env=dataclasses.replace(SMALL, max_steps=30))
    assert isinstance(direct, gymnasium.Env) and direct.unwrapped is direct
    assert direct.observation_space == gymnasium.spaces.Box(-np.inf, np.inf, (direct.observation_size,), np.float32)
    assert direct.action_space == gymnasium.spaces.Box(-1.0, 1.0, (direct.action_size,), np.float32)
    _check(direct)


def test_direct_env_seeding_and_final_metrics():
    direct = PressurePlateDirectEnv(env=dataclasses.replace(SMALL, max_steps=300))
    for seed in range(6):  # the team size is the draw of np.random.default_rng(seed), as before
        direct.reset(seed=seed)
        assert direct.env.config.robots == direct.robots[np.random.default_rng(seed).integers(3)]
    a, b = PressurePlateDirectEnv(), PressurePlateDirectEnv()
    a.reset(seed=9), b.reset(seed=9)
    assert np.array_equal(a.reset()[0], b.reset()[0])  # unseeded resets continue the seeded stream
    obs, info = direct.reset(seed=1)
    assert direct.env.config.robots == 3 and obs in direct.observation_space and info == {}
    e, done, steps, total = direct.env, False, 0, 0.0
    while not done:
        act, c = _oracle(e), e.config
        flat = np.zeros(direct.action_size)
        flat[:2] = act[QUADROTOR] / c.drone_speed
        for i, agent in enumerate(e.robot_agents):
            flat[2 + 2 * i:4 + 2 * i] = act[agent] / c.ground_speed
        obs, reward, term, trunc, info = direct.step(flat)
        steps, total, done = steps + 1, total + reward, term or trunc
        assert obs in direct.observation_space and isinstance(reward, float)
        assert info == {} or done
    assert term and set(info) == {"stage_fraction", "success", "stage", "steps", "return"}
    assert info["success"] and info["stage"] == 3 and info["stage_fraction"] == 1.0
    assert info["steps"] == steps == e.steps and info["return"] == pytest.approx(total)
