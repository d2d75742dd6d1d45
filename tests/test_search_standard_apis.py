"""The search task's environments are the standard types and pass the standard checkers.

``SearchEnv``: PettingZoo's ``parallel_api_test``, a global ``state()`` in ``state_space``, infos of
fixed-shape arrays under string keys, and TorchRL's ``PettingZooWrapper`` + ``check_env_specs``.
``SearchDirectEnv``: a ``gymnasium.Env`` that passes ``gymnasium.utils.env_checker.check_env``.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

pytest.importorskip("pymunk")
gymnasium = pytest.importorskip("gymnasium")

from wtfg.tasks.search.env import GROUND, QUADROTOR, SearchConfig, SearchEnv  # noqa: E402
from wtfg.tasks.search.training import SearchDirectEnv  # noqa: E402

SMALL = SearchConfig(targets=3, obstacles=2, max_steps=40)

# The only complaint check_env may make: the observation boxes declare no bounds (positions,
# velocities and LiDAR ranges have none worth declaring), and check_env warns about every infinite
# Box bound. Anything else it warns about fails the test.
INFINITE_BOUND = ("minimum value is -infinity", "maximum value is infinity")


def _greedy(env: SearchEnv, rng) -> dict:
    """The ground robot heads for the nearest uncollected target; the quadrotor wanders."""
    p = env.world.position(GROUND)
    todo = env.layout.targets[~env.collected]
    d = todo[np.argmin(np.linalg.norm(todo - p, axis=1))] - p
    return {QUADROTOR: rng.uniform(-1, 1, 2), GROUND: env.config.ground_speed * d / (np.linalg.norm(d) + 1e-9)}


def test_search_env_passes_the_parallel_api_test():
    from pettingzoo.test import parallel_api_test

    env = SearchEnv(SMALL)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", module="pettingzoo")  # its complaints are warnings: make them fail
        parallel_api_test(env, num_cycles=SMALL.max_steps + 5)  # past max_steps: the episode ends in the test


def test_state_lies_in_state_space_and_holds_the_observations_and_the_true_world():
    env = SearchEnv(SMALL)
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    space = env.state_space
    assert isinstance(space, gymnasium.spaces.Box) and space.dtype == np.float32
    G2, n, M, K = env.spec.cells, SMALL.lidar_rays, SMALL.targets, SMALL.obstacles
    assert space.shape == (env.state_size(),) == ((6 + 2 * G2 + 1) + (4 + 2 * n) + 4 * M + 2 * K + 1,)
    obs, _ = env.reset(seed=4)
    rng = np.random.default_rng(0)
    while True:
        s = env.state()
        assert s.shape == space.shape and s.dtype == np.float32 and s in space
        if obs:
            assert np.array_equal(s[:space.shape[0] - 4 * M - 2 * K - 1], np.concatenate([obs[QUADROTOR], obs[GROUND]]))
        rest = s[space.shape[0] - 4 * M - 2 * K - 1:]
        np.testing.assert_allclose(rest[:2 * M], env.layout.targets.ravel(), rtol=1e-6)
        assert rest[2 * M:3 * M].tolist() == env.collected.tolist()
        assert rest[3 * M:4 * M].tolist() == env.discovered.tolist()
        np.testing.assert_allclose(rest[4 * M:-1], env.layout.obstacles.ravel(), rtol=1e-6)
        assert rest[-1] == pytest.approx(env.steps / SMALL.max_steps)
        if env.finished:
            break
        obs, *_ = env.step(_greedy(env, rng))
    assert s[-1] > 0 and env.state() is not env.state()  # defined at the end too, a fresh array each call


def test_infos_are_fixed_shape_arrays_under_string_keys_and_collected_now_marks_each_collection():
    env = SearchEnv(dataclasses.replace(SMALL, max_steps=300))
    _, infos = env.reset(seed=5)
    shapes = {a: {k: np.shape(v) for k, v in infos[a].items()} for a in env.possible_agents}
    M, K = SMALL.targets, SMALL.obstacles
    assert shapes[QUADROTOR] == {"drone_position": (2,), "grid_seen": (100,), "grid_values": (100,),
                                 "sightings": (M, 2), "sightings_mask": (M,),
                                 "obstacle_sightings": (K, 2), "obstacle_sightings_mask": (K,)}
    assert shapes[GROUND] == {"ground_position": (2,), "lidar_targets": (M, 2), "lidar_targets_mask": (M,),
                              "collected": (M,), "collected_now": (M,)}
    assert not infos[GROUND]["collected_now"].any()
    rng, collected_at = np.random.default_rng(1), np.full(M, -1)
    while not env.finished:
        before = env.collected.copy()
        _, rewards, _, _, infos = env.step(_greedy(env, rng))
        for a in env.possible_agents:
            assert {k: np.shape(v) for k, v in infos[a].items()} == shapes[a]
            assert all(isinstance(k, str) and isinstance(v, np.ndarray) for k, v in infos[a].items())
        now = infos[GROUND]["collected_now"]
        assert now.dtype == bool and now.tolist() == (env.collected & ~before).tolist()
        collected_at[now] = env.steps
        assert rewards[GROUND] >= 10 * now.sum() - 0.1 - 1e-9
        r = env.readings  # the same readings as the env's {index: offset} dicts
        for key, agent in (("sightings", QUADROTOR), ("obstacle_sightings", QUADROTOR), ("lidar_targets", GROUND)):
            mask = infos[agent][f"{key}_mask"]
            assert np.flatnonzero(mask).tolist() == sorted(r[key])
            for i, v in r[key].items():
                assert np.array_equal(infos[agent][key][i], v)
            assert not infos[agent][key][~mask].any()
    assert env.collected.all() and (collected_at > 0).all()


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested")  # it pins pettingzoo 1.24.3 in its CI
def test_torchrl_pettingzoo_wrapper_wraps_it_and_check_env_specs_passes():
    pytest.importorskip("torchrl")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = SearchEnv(dataclasses.replace(SMALL, max_steps=12))
    # The options for a heterogeneous 2-agent parallel env:
    # * group_map=None: the default for a parallel env groups agents named ``name_<int>``; ours are not,
    #   so each robot is its own group. That is what this env needs: the two observations (and
    #   infos) differ in shape and could not be stacked into one group.
    # * use_mask=False: both robots are live from reset to the end of the episode and finish on the
    #   same step, so no agent is ever absent from a step's dicts (the mask is for agents that drop out).
    # * categorical_actions: only applies to discrete action spaces; both are velocity Boxes.
    # * return_state=True: the global state() for a centralised critic, its spec from state_space.
    w = PettingZooWrapper(env, return_state=True, group_map=None, use_mask=False, seed=0)
    assert w.group_map == {QUADROTOR: [QUADROTOR], GROUND: [GROUND]}
    assert w.observation_spec["state"].shape == env.state_space.shape
    check_env_specs(w, seed=0)
    td = w.rollout(20, break_when_any_done=False)  # over an episode end (12 steps) and the reset after it
    assert td["next", "done"].squeeze(-1).nonzero().flatten().tolist() == [11]
    assert td["next", GROUND, "info", "collected_now"].shape == (20, 1, SMALL.targets)
    assert td["next", QUADROTOR, "info", "sightings"].shape == (20, 1, SMALL.targets, 2)


def _check(env) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)  # no rendering (render_mode None): nothing to check there
    other = [str(w.message) for w in caught if not any(s in str(w.message) for s in INFINITE_BOUND)]
    assert other == [], other


def test_direct_env_is_a_gymnasium_env_and_passes_check_env():
    direct = SearchDirectEnv(targets=(2, 3), env=dataclasses.replace(SMALL, max_steps=30))
    assert isinstance(direct, gymnasium.Env) and direct.unwrapped is direct
    assert direct.observation_space == gymnasium.spaces.Box(-np.inf, np.inf, (direct.observation_size,), np.float32)
    assert direct.action_space == gymnasium.spaces.Box(-1.0, 1.0, (4,), np.float32)
    _check(direct)


def test_direct_env_seeding_and_final_metrics():
    direct = SearchDirectEnv(env=dataclasses.replace(SMALL, max_steps=300))
    for seed in range(6):  # the target count is the draw of np.random.default_rng(seed), as before
        direct.reset(seed=seed)
        assert direct.env.config.targets == direct.targets[np.random.default_rng(seed).integers(4)]
    a, b = SearchDirectEnv(), SearchDirectEnv()
    a.reset(seed=9), b.reset(seed=9)
    assert np.array_equal(a.reset()[0], b.reset()[0])  # unseeded resets continue the seeded stream
    obs, info = direct.reset(seed=3)
    assert obs in direct.observation_space and info == {}
    rng, done, steps, collected_at = np.random.default_rng(0), False, 0, np.full(direct.env.config.targets, -1)
    while not done:
        act = _greedy(direct.env, rng)
        c = direct.env.config
        before = direct.env.collected.copy()
        obs, reward, term, trunc, info = direct.step(np.concatenate([act[QUADROTOR] / c.drone_speed,
                                                                     act[GROUND] / c.ground_speed]))
        steps += 1
        collected_at[direct.env.collected & ~before] = steps
        done = term or trunc
        assert obs in direct.observation_space and isinstance(reward, float)
        assert info == {} or done
    assert term and set(info) == {"efficiency", "found", "targets", "steps", "return"}
    assert info["found"] == info["targets"] == direct.env.config.targets and info["steps"] == steps
    assert np.array_equal(direct.collected_at, collected_at) and 0 < info["efficiency"] <= 1
