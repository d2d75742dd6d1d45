"""Drivers: what feeds a graph its measurements, step by step.

A driver wraps a simulator, a recorded run log or the hardware behind one
interface, :class:`Driver`. Swapping the driver is the sim-to-real step: the graph,
the estimator and the policy do not change.

Each step yields a :class:`Frame`: the measurements that arrived (sensors are
asynchronous, so a sensor with nothing new is simply absent), the actions applied
to reach the frame, and the ground truth where one is known (simulation, replay of
a simulated run).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Protocol, runtime_checkable

import numpy as np


def _frozen_arrays(values: Mapping[str, object]) -> Mapping[str, np.ndarray]:
    return MappingProxyType({str(name): np.asarray(value) for name, value in values.items()})


@dataclass(frozen=True, eq=False)
class Frame:
    """What a driver observed at one step.

    Attributes:
        step: The step index (0 at reset).
        time: Seconds since reset.
        measurements: Sensor readings by sensor name; a sensor without a new
            reading this step is absent.
        actions: The actions applied to reach this frame, by actuator name
            (empty at reset).
        ground_truth: True world quantities by name, where known.
    """

    step: int
    time: float
    measurements: Mapping[str, np.ndarray] = field(default_factory=dict)
    actions: Mapping[str, np.ndarray] = field(default_factory=dict)
    ground_truth: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("measurements", "actions", "ground_truth"):
            object.__setattr__(self, name, _frozen_arrays(getattr(self, name)))


@runtime_checkable
class Driver(Protocol):
    """The source of frames a graph runs on: a simulator, a log replay or a robot."""

    def reset(self, seed: int | None = None) -> Frame:
        """Start a run and return its first frame.

        Args:
            seed: Seeds the run's randomness, where the driver has any.

        Returns:
            The frame at step 0 (no actions).
        """
        ...

    def step(self, actions: Mapping[str, np.ndarray]) -> Frame:
        """Apply ``actions`` and return the next frame.

        Args:
            actions: Commands by actuator name.

        Returns:
            The frame one step later.
        """
        ...

    @property
    def done(self) -> bool:
        """Whether the run is over (no further :meth:`step`)."""
        ...


class ReplayExhaustedError(RuntimeError):
    """Stepping a :class:`ReplayDriver` past its last recorded frame."""


def _as_array(value: object) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype == object:  # nulls stand for NaN/inf in JSON
        array = np.asarray(value, dtype=np.float64)
    return array


class ReplayDriver:
    """Replay the frames of a run log as a :class:`Driver`.

    Reads the ``/sensors/*``, ``/actions/*`` and ``/ground_truth/*`` topics that
    :meth:`wtfg.runlog.RunLogWriter.write_frame` writes and groups them by step;
    a step with no such message has no frame. A replay cannot be steered:
    :meth:`step` ignores the actions it is given and returns the next recorded
    frame, with the recorded actions. The whole log is read at construction.

    Args:
        path: The run log (a finished or interrupted one).

    Raises:
        ValueError: If the file is not a run log.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        from wtfg.runlog import FRAME_PREFIXES, RunLogReader

        reader = RunLogReader(path)
        self.path = reader.path
        by_topic = {prefix: kind for kind, prefix in FRAME_PREFIXES.items()}
        topics = [t for t in reader.topics() if t.startswith(tuple(by_topic))]
        steps: dict[int, dict] = {}
        for record in reader.records(topics=topics):
            prefix = next(p for p in by_topic if record.topic.startswith(p))
            entry = steps.setdefault(record.step, {"time": record.message.get("time", record.log_time * 1e-9),
                                                   "measurements": {}, "actions": {}, "ground_truth": {}})
            entry[by_topic[prefix]][record.topic[len(prefix):]] = _as_array(record.message["value"])
        self._frames = [Frame(step=step, **steps[step]) for step in sorted(steps)]
        self._index = -1

    def __len__(self) -> int:
        return len(self._frames)

    def frames(self) -> Iterator[Frame]:
        """All recorded frames in step order (independent of :meth:`reset`/:meth:`step`)."""
        return iter(self._frames)

    def reset(self, seed: int | None = None) -> Frame:
        """Rewind to the first recorded frame; ``seed`` is ignored (a replay is fixed)."""
        if not self._frames:
            raise ReplayExhaustedError(f"run log {self.path} has no recorded frames")
        self._index = 0
        return self._frames[0]

    def step(self, actions: Mapping[str, np.ndarray] | None = None) -> Frame:
        """Return the next recorded frame; ``actions`` are ignored.

        Raises:
            RuntimeError: Before :meth:`reset`.
            ReplayExhaustedError: After the last frame.
        """
        if self._index < 0:
            raise RuntimeError("ReplayDriver.step() called before reset()")
        if self._index + 1 >= len(self._frames):
            raise ReplayExhaustedError(
                f"replay of {self.path} is over after {len(self._frames)} frames (check .done)")
        self._index += 1
        return self._frames[self._index]

    @property
    def done(self) -> bool:
        """Whether the last recorded frame has been returned."""
        return self._index + 1 >= len(self._frames)
