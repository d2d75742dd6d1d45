"""The Plaza data as a :class:`wtfg.drivers.Driver`: one frame per recorded event, in time order.

Frame 0 is the start (the initial ground-truth pose, no measurement). Every later frame is
one event: an odometry reading (action ``odometry = (d, Δθ)``) or one range (measurement
``range_<beacon id>``). Ground truth ``robot`` (position, interpolated at the frame time) rides
on every frame, the surveyed ``beacon_<id>`` positions on frame 0. Times are seconds since the
start of the odometry.

**Motion at a range's time** (``interpolate=True``, the default). An odometry reading at ``t_j``
reports the motion since the previous one, ``t_{j-1}``; a range taken between them was taken
from a pose part of the way along. The range's frame carries the fraction
``(t − t_{j-1}) / (t_j − t_{j-1})`` of reading ``j`` (past the previous range's share), and the
reading's own frame the rest, so each range is fused at the pose of its own time and the
frames' motion still sums to the readings' exactly. This waits for reading ``j`` before a
range between ``t_{j-1}`` and ``t_j`` is fused: in a live system, a buffer of one odometry
period (0.2 s on Plaza1, 0.1 s on Plaza2). Plaza2's robot drives 3.6 m/s, so a range fused at
the last odometry pose instead is up to 0.36 m out of place; the recursive RMSE drops from 0.461
to 0.429 m (Plaza1: 0.361 to 0.331 m). ``interpolate=False``: every range frame at the last
odometry pose, no motion of its own.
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
        interpolate: give each range frame the odometry up to its own time (module docstring).
    """

    def __init__(self, dataset: PlazaDataset, interpolate: bool = True):
        self.dataset, self.interpolate = dataset, bool(interpolate)
        odo, rng = dataset.odometry, dataset.ranges
        times = np.concatenate((odo[:, 0], rng[:, 0]))
        kinds = np.concatenate((np.zeros(len(odo), int), np.ones(len(rng), int)))
        index = np.concatenate((np.arange(len(odo)), np.arange(len(rng))))
        order = np.lexsort((index, kinds, times))  # by time; odometry before a range at the same time
        self._events = np.stack((kinds[order], index[order]), axis=1)
        self._times = times[order]
        self._truth = dataset.truth_at(self._times)
        self._index = -1
        self._share = self._motion_shares() if self.interpolate else None

    def _motion_shares(self) -> list[tuple[int, float]]:
        """Per event, ``(reading, fraction)``: the odometry reading whose motion the event's frame carries a part
        of, and that part. A range gets its share of the reading whose period holds its time (none past the
        last reading); a reading, what its ranges left."""
        odo, ds = self.dataset.odometry, self.dataset
        ends = odo[:, 0]
        starts = np.concatenate(([ds.start_time], ends[:-1]))
        shares = []
        done = np.zeros(len(odo))  # the part of each reading's period already given to ranges
        for (kind, j), t in zip(self._events, self._times):
            if kind == 0:
                shares.append((int(j), 1.0 - done[j]))
                continue
            k = int(np.searchsorted(ends, t, side="right"))  # starts[k] <= t < ends[k]
            share = 0.0
            if k < len(odo) and ends[k] > starts[k]:
                reached = min(max((t - starts[k]) / (ends[k] - starts[k]), 0.0), 1.0)
                share = max(reached - done[k], 0.0)
                done[k] += share
            shares.append((k, share))
        return shares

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
        reading, share = (j, 1.0) if self._share is None else self._share[i - 1]
        if kind == 0:
            return Frame(step=i, time=t - self.t0, actions={ACTION: ds.odometry[j, 1:3] * share}, ground_truth=truth)
        row = ds.ranges[j]
        actions = {ACTION: ds.odometry[reading, 1:3] * share} if self._share is not None and share else {}
        return Frame(step=i, time=t - self.t0, measurements={range_sensor(row[2]): row[3:4].copy()},
                     actions=actions, ground_truth=truth)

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
