"""Drivers: frames, and replaying a run log as a driver."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wtfg.drivers import Driver, Frame, ReplayDriver, ReplayExhaustedError
from wtfg.runlog import RunLogWriter

REPO = Path(__file__).resolve().parents[1]


def _recorded_frames() -> list[Frame]:
    """Three frames: GPS only at steps 0 and 2 (an asynchronous sensor)."""
    frames = []
    for k in range(3):
        measurements = {"imu": np.array([0.1 * k, -1.0, 9.81])}
        if k % 2 == 0:
            measurements["gps"] = np.array([[k, 1.0], [2.0, 3.0]])
        actions = {} if k == 0 else {"thrust": np.array([0.5 * k])}
        frames.append(Frame(step=k, time=0.25 * k, measurements=measurements, actions=actions,
                            ground_truth={"pose": np.array([k, 0.0, np.nan])}))
    return frames


def _assert_same(a: Frame, b: Frame) -> None:
    assert (a.step, a.time) == (b.step, b.time)
    for field in ("measurements", "actions", "ground_truth"):
        left, right = getattr(a, field), getattr(b, field)
        assert set(left) == set(right), field
        for name in left:
            np.testing.assert_array_equal(left[name], right[name], err_msg=f"{field}[{name}]")
            assert left[name].shape == right[name].shape


@pytest.fixture
def log_path(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    with pytest.warns(UserWarning, match="null"), RunLogWriter(path, dt=0.25) as log:
        for frame in _recorded_frames():
            log.write_frame(frame)
            log.write("/beliefs/pose", frame.step, {"mean": [0.0], "cov": [[1.0]]})  # not part of frames
            log.end_step()
    return path


def test_frame_is_read_only_and_holds_arrays() -> None:
    frame = Frame(step=0, time=0.0, measurements={"imu": [1.0, 2.0]})
    assert isinstance(frame.measurements["imu"], np.ndarray)
    assert dict(frame.actions) == {} and dict(frame.ground_truth) == {}
    with pytest.raises(TypeError):
        frame.measurements["gps"] = np.zeros(2)  # type: ignore[index]
    with pytest.raises(AttributeError):
        frame.step = 1  # type: ignore[misc]


def test_replay_returns_the_recorded_frames(log_path: Path) -> None:
    replay = ReplayDriver(log_path)
    assert isinstance(replay, Driver)
    assert len(replay) == 3
    for got, want in zip(replay.frames(), _recorded_frames(), strict=True):
        _assert_same(got, want)
    frames = list(replay.frames())
    assert "gps" not in frames[1].measurements
    assert dict(frames[0].actions) == {}


def test_replay_steps_ignore_actions_and_end_with_an_error(log_path: Path) -> None:
    replay = ReplayDriver(log_path)
    with pytest.raises(RuntimeError, match="before reset"):
        replay.step({})
    want = _recorded_frames()
    _assert_same(replay.reset(seed=123), want[0])
    assert not replay.done
    _assert_same(replay.step({"thrust": np.array([99.0])}), want[1])  # recorded action, not 99
    _assert_same(replay.step({}), want[2])
    assert replay.done
    with pytest.raises(ReplayExhaustedError, match="over after 3 frames"):
        replay.step({})
    _assert_same(replay.reset(), want[0])  # a replay can be rewound


def test_replay_of_a_log_without_frames(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    with RunLogWriter(path) as log:
        log.write("/policy/pi", 0, {"choice": "push"})
    replay = ReplayDriver(path)
    assert len(replay) == 0 and replay.done
    with pytest.raises(ReplayExhaustedError, match="no recorded frames"):
        replay.reset()


def test_importing_drivers_does_not_import_mcap() -> None:
    # A bare package stands in for wtfg/__init__.py, so that only wtfg.drivers is imported.
    code = (f"import sys, types; pkg = types.ModuleType('wtfg'); pkg.__path__ = [{str(REPO / 'wtfg')!r}]; "
            "sys.modules['wtfg'] = pkg; import wtfg.drivers; "
            "assert not any(m.startswith('mcap') for m in sys.modules), 'mcap imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
