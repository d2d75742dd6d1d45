"""Re-run estimation from a run log and compare with the beliefs it recorded.

The log's metadata names the task that recorded it (``"task"``); that task's
:attr:`wtfg.task.Task.replay_graph` rebuilds the graph from the rest of the metadata, so a log is
self-describing; the :class:`wtfg.drivers.ReplayDriver` feeds its sensor
and action topics back into that graph. Estimation on recorded data is this, with a driver.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wtfg.graph import Graph


@dataclass(frozen=True)
class ReplayReport:
    """Largest differences between replayed and logged beliefs, per estimator."""

    log: Path
    steps: int
    mean_diff: dict[str, float]
    cov_diff: dict[str, float]

    @property
    def max_mean_diff(self) -> float:
        return max(self.mean_diff.values(), default=0.0)

    @property
    def max_cov_diff(self) -> float:
        return max(self.cov_diff.values(), default=0.0)


def graph_of_log(metadata: dict[str, str]) -> Graph:
    """The graph a log was recorded with, rebuilt by the task its metadata names."""
    from wtfg.task import get_task

    name = metadata.get("task")
    if not name:
        raise ValueError(
            "this log does not say which task recorded it (metadata 'task'); "
            "replay it from Python with ReplayDriver and your own graph instead"
        )
    task = get_task(name)
    if task.replay_graph is None:
        raise ValueError(f"task {name!r} cannot rebuild the graph of its logs (it declares no replay_graph)")
    try:
        return task.replay_graph(metadata)
    except KeyError as err:
        raise ValueError(f"this log's metadata lacks {err}: it was not written by `wtfg run {name}` (or by an older "
                         "wtfg), so its graph cannot be rebuilt") from None


def replay_log(path: str | Path, *, progress: bool = False) -> ReplayReport:
    """Re-run the estimators of the log's graph on its recorded sensors and actions."""
    from wtfg.drivers import ReplayDriver
    from wtfg.loop import run
    from wtfg.runlog import RunLogReader

    path = Path(path)
    reader = RunLogReader(path)
    graph = graph_of_log(reader.metadata).build()
    logged: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
    for topic, step, msg in reader.messages(prefix="/beliefs/"):
        logged[(topic.removeprefix("/beliefs/"), step)] = (np.asarray(msg["mean"]), np.asarray(msg["cov"]))
    driver = ReplayDriver(path)
    rollout = run(graph, driver, None, steps=len(driver), progress=progress)
    dm = {n: 0.0 for n in graph.estimators}
    dc = {n: 0.0 for n in graph.estimators}
    for frame, result in zip(rollout.frames, rollout.results):
        for n, b in result.beliefs.items():
            if (n, frame.step) not in logged:
                continue
            mean, cov = logged[(n, frame.step)]
            dm[n] = max(dm[n], float(np.abs(b.mean.numpy() - mean).max()))
            dc[n] = max(dc[n], float(np.abs(b.cov.numpy() - cov).max()))
    return ReplayReport(path, rollout.steps, dm, dc)
