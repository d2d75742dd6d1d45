"""The Plaza data as a :class:`wtfg.drivers.Driver`: one frame per recorded event, in time order.

Frame 0 is the start (the initial ground-truth pose, no measurement). Every later frame is
one event: an odometry reading (action ``odometry = (d, Δθ)``, no measurement) or one range
(measurement ``range_<beacon id>``, no motion). Ground truth ``robot`` (position, interpolated
at the frame time) rides on every frame, the surveyed ``beacon_<id>`` positions on frame 0.
Times are seconds since the start of the odometry.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping

import numpy as np
from wtfg.tasks.plaza.data import PlazaDataset

from wtfg.drivers import Frame

ACTION = "odometry"


def range_sensor(beacon_id: int) -> str:
    return f"range_{int(beacon_id)}"


class PlazaDriver:
    """Replays a :class:`PlazaDataset` event by event (a driver cannot steer recorded data).

    Args:
        dataset: the loaded dataset (use :meth:`PlazaDataset.prefix` for a part of it).
    """

    def __init__(self, dataset: PlazaDataset):
        self.dataset = dataset
        odo, rng = dataset.odometry, dataset.ranges
        times = np.concatenate((odo[:, 0], rng[:, 0]))
        kinds = np.concatenate((np.zeros(len(odo), int), np.ones(len(rng), int)))
        index = np.concatenate((np.arange(len(odo)), np.arange(len(rng))))
        order = np.lexsort((index, kinds, times))  # by time; odometry before a range at the same time
        self._events = np.stack((kinds[order], index[order]), axis=1)
        self._times = times[order]
        self._truth = dataset.truth_at(self._times)
        self._index = -1

    def __len__(self) -> int:
        """Number of frames (the start frame plus one per event)."""
        return len(self._events) + 1

    @property
    def t0(self) -> float:
        return self.dataset.start_time

    def frame(self, i: int) -> Frame:
        """Frame ``i`` (0: the start)."""
        ds = self.dataset
        if i == 0:
            truth = {"robot": ds.start_pose[:2]} | {f"beacon_{k}": v for k, v in ds.beacons.items()}
            return Frame(step=0, time=0.0, ground_truth=truth)
        kind, j = self._events[i - 1]
        t = float(self._times[i - 1])
        truth = {"robot": self._truth[i - 1]}
        if kind == 0:
            return Frame(step=i, time=t - self.t0, actions={ACTION: ds.odometry[j, 1:3].copy()}, ground_truth=truth)
        row = ds.ranges[j]
        return Frame(step=i, time=t - self.t0, measurements={range_sensor(row[2]): row[3:4].copy()},
                     ground_truth=truth)

    def frames(self):
        return (self.frame(i) for i in range(len(self)))

    def reset(self, seed: int | None = None) -> Frame:
        """Rewind to the start frame; ``seed`` is ignored (recorded data is fixed)."""
        self._index = 0
        return self.frame(0)

    def step(self, actions: Mapping[str, np.ndarray] | None = None) -> Frame:
        """The next recorded event; ``actions`` are ignored."""
        if self._index < 0:
            raise RuntimeError("PlazaDriver.step() called before reset()")
        if self.done:
            raise RuntimeError(f"{self.dataset.name} is over after {len(self)} frames (check .done)")
        self._index += 1
        return self.frame(self._index)

    @property
    def done(self) -> bool:
        return self._index + 1 >= len(self)


def to_mcap(dataset: PlazaDataset, path: str | os.PathLike) -> str:
    """Write ``dataset`` as a run log (MCAP, Foxglove-readable) that :class:`wtfg.drivers.ReplayDriver`
    reads back frame for frame. Returns the path."""
    from wtfg.runlog import RunLogWriter

    driver = PlazaDriver(dataset)
    dt = max(dataset.duration / max(len(driver) - 1, 1), 1e-3)
    meta = {"dataset": dataset.name, "source": dataset.path, "t0": repr(dataset.start_time),
            "beacons": json.dumps({str(k): v.tolist() for k, v in dataset.beacons.items()})}
    with RunLogWriter(path, metadata=meta, dt=dt) as w:
        for i, frame in enumerate(driver.frames()):
            w.write_frame(frame)
            if i % 500 == 0:
                w.end_step()
        w.end_step()
    return os.fspath(path)
