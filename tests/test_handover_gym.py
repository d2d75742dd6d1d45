"""The handover's environments are standard Gymnasium environments (``gymnasium.utils.env_checker``).

One robosuite environment is shared by the module (``handover_env``); ``check_env`` resets it about a
dozen times (each a model rebuild, ~0.3 s), about 4 s per environment.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("robosuite")
gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

HANDOVER_HORIZON = 30

# The only complaint check_env may make: several entries (positions, joint angles, grip forces, the
# flat view of them) have no physical bound worth declaring, and check_env warns about every
# infinite Box bound. Anything else it warns about fails the test.
INFINITE_BOUND = ("minimum value is -infinity", "maximum value is infinity")


def _check(env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)  # rendering is off (render_mode None): nothing to check there
    other = [str(w.message) for w in caught if not any(s in str(w.message) for s in INFINITE_BOUND)]
    assert other == [], other


@pytest.fixture(scope="module")
def direct(handover_env):
    from wtfg.tasks.handover.direct import HandoverDirectEnv

    return HandoverDirectEnv(handover_env)


def test_handover_env_passes_check_env(handover_env):
    env = handover_env
    assert isinstance(env, gymnasium.Env) and env.unwrapped is env
    assert isinstance(env.observation_space, gymnasium.spaces.Dict)
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (8,), np.float64)
    assert env.render_mode is None and env.metadata["render_modes"] == ["rgb_array"]
    _check(env)


def test_direct_env_passes_check_env(direct):
    from wtfg.tasks.handover.direct import OBSERVATION_SIZE

    assert isinstance(direct, gymnasium.Env) and direct.unwrapped is direct
    space = direct.observation_space
    assert isinstance(space, gymnasium.spaces.Box) and space.shape == (OBSERVATION_SIZE,)
    assert space.dtype == np.float32
    assert direct.action_space == direct.env.action_space and direct.action_space is not direct.env.action_space
    _check(direct)


def test_seeded_reset_draws_what_default_rng_draws_and_reset_continues_the_stream(handover_env):
    from wtfg.tasks.handover.conditions import sample_scenario

    env, cfg = handover_env, handover_env.config
    rng = np.random.default_rng(7)  # what reset(seed=7) used before the env was a gymnasium.Env
    first, second = (sample_scenario(rng, cfg.condition, cfg.obstacles) for _ in range(2))
    _, info = env.reset(seed=7)
    assert info["scenario"] == first and env.np_random_seed == 7
    _, info = env.reset()
    assert info["scenario"] == second
    _, info = env.reset(seed=np.int64(7))  # a NumPy integer seed is the same seed
    assert info["scenario"] == first


def test_every_observation_of_a_direct_episode_lies_in_its_space(direct):
    obs, _ = direct.reset(seed=9)
    assert obs in direct.observation_space
    raw = direct.env.observation()
    assert raw in direct.env.observation_space
    rng, done = np.random.default_rng(2), False
    while not done:
        obs, _, terminated, truncated, _ = direct.step(rng.uniform(-1.5, 1.5, 8))  # outside the box: clipped
        assert obs in direct.observation_space
        done = terminated or truncated
    assert direct.env.observation() in direct.env.observation_space
