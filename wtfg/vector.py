"""Vectorised episodes: ``B`` environments of one task, their graphs advanced together in torch.

:func:`play_batched` plays a list of seeded episodes of one policy on ``batch`` copies of the
task's :class:`wtfg.task.Episodes` — each with its own driver (simulator) and its own policy
instance — whose estimators are the copies of one :class:`wtfg.batched.BatchedGraph` per graph
structure. Each copy runs exactly :func:`wtfg.loop.run`'s loop (graph step, policy, driver step;
at most ``horizon`` steps, ending on the driver's end or :meth:`~wtfg.task.Episodes.stop`), only
the graph step of all copies is one torch computation (``envs=`` steps the copies whose episodes
are running). When a copy's episode ends its metrics are taken and the copy starts the next
waiting seed at once (auto-reset, inside the batch): no copy idles while seeds wait.

**Results do not depend on** ``batch``: an episode is played by one copy from its reset to its end,
its environment seeded by its own seed, and a copy's graph update, goals and paths do not read
any other copy (tested to round-off, 1e-12, in ``tests/test_batched_tasks.py``). The episodes are
returned in the order of ``seeds`` whatever order they finished in.

**Against the GTSAM backend** the batched estimators are the filters (one Gauss–Newton step per
update) where the tasks' GTSAM estimators are fixed-lag smoothers; on the task graphs their
estimates agree to 1e-12 (``benchmarks/README.md``), so the same seeds give the same episodes
(``tests/test_vector.py`` checks every task's AICON policy episode by episode). Where the smoother's
relinearisation matters, they do not: on the demo graph (a range–bearing sighting of a far target
from a broad prior, where one Gauss–Newton step is poor and the smoother re-solves its window)
AICON reaches the target on seeds 100–109 10 times in 10 on GTSAM (target estimate 0.03 m off at
the end) and once on the batched filter (0.7–6 m off). ``iterations=3`` (an iterated EKF,
:class:`wtfg.batched.BatchedGraph`) reaches it 10 times in 10, 0.04 m off at most; on the task
graphs 1 and 3 give the GTSAM episodes alike. Check such a graph against the GTSAM backend before
batching it.

The per-copy policy sees the copy's step as the single graph's :class:`wtfg.graph.StepResult`
(:meth:`wtfg.batched.BatchedStepResult.copy`) and, as its ``graph`` argument, a view of its own
episode's built graph whose :attr:`~wtfg.graph.AiconGraph.last_measurements` are this copy's, so
every task's policies run unchanged. Batched episodes write no MCAP logs (``wtfg run`` on the
GTSAM backend does).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from wtfg.belief import DTYPE

__all__ = ["play_batched", "stack_actions", "stack_measurements", "step_frames"]


def stack_measurements(frames: Sequence, sensors: Mapping) -> dict[str, np.ndarray]:
    """Sensor → ``(k, m)`` readings of ``k`` frames, a NaN row where a frame has no reading of that sensor.

    A reading of the wrong size raises a ``ValueError`` that names the sensor and the frame.
    """
    k = len(frames)
    out = {}
    for name, sensor in sensors.items():
        rows = np.full((k, sensor.dim), np.nan)
        for i, f in enumerate(frames):
            v = f.measurements.get(name)
            if v is None:
                continue
            v = np.asarray(v, dtype=np.float64).reshape(-1)
            if v.size != sensor.dim:
                raise ValueError(f"sensor '{name}': frame {i} (step {f.step}) has a reading of {v.size} values, "
                                 f"the sensor has dimension {sensor.dim}")
            rows[i] = v
        out[name] = rows
    return out


def stack_actions(actions: Sequence[Mapping[str, np.ndarray]], specs: Mapping) -> dict[str, np.ndarray]:
    """Action → ``(k, d)`` of ``k`` copies' applied actions (zero where a copy applied none, as at a reset)."""
    out = {}
    for name, spec in specs.items():
        rows = np.zeros((len(actions), spec.dim))
        for i, a in enumerate(actions):
            v = a.get(name)
            if v is not None:
                rows[i] = np.asarray(v, dtype=np.float64).reshape(-1)
        out[name] = rows
    return out


def step_frames(graph, frames: Sequence, envs) -> tuple:
    """One :meth:`wtfg.batched.BatchedGraph.step` of the copies ``envs`` (increasing) on their ``frames``
    (readings and the actions that led to them); returns ``(result, readings)``, the readings as stacked by
    :func:`stack_measurements`."""
    z = stack_measurements(frames, graph.sensors)
    u = stack_actions([f.actions for f in frames], graph.actions)
    out = graph.step({n: torch.from_numpy(v) for n, v in z.items()},
                     {n: torch.from_numpy(v) for n, v in u.items()}, envs=envs)
    return out, z


class CopyView:
    """A policy's ``graph`` argument in a batched episode: the copy's built graph (its structure, actions,
    sensors, goals) with the copy's own last measurements."""

    def __init__(self, graph):
        self._graph = graph
        self._last: dict[str, torch.Tensor] | None = None

    @property
    def last_measurements(self) -> dict[str, torch.Tensor] | None:
        """This copy's finite readings of the last step (sensor → tensor), as on the single graph."""
        return None if self._last is None else dict(self._last)

    def __getattr__(self, name):
        return getattr(self._graph, name)


@dataclass
class _Copy:
    """One copy's episode in flight."""

    seed: int
    index: int  # position in the seed list
    graph: int  # id of slot 0's built graph for the episode's seed (the batched graph's key)
    view: CopyView
    frame: object
    actions: dict = field(default_factory=dict)
    rollout: object = None
    steps: int = 0


def play_batched(task, policy: str, seeds: Sequence[int], configs: Mapping | None = None, *, batch: int = 8,
                 checkpoint=None, keep: bool = False, on_episode: Callable | None = None,
                 iterations: int = 1) -> list:
    """Play one episode per seed of ``policy`` on ``batch`` environments at once (module docstring).

    Args:
        task: the task (or its name).
        policy: one of ``task.policies``.
        seeds: the episodes' environment seeds.
        configs: option group → config (default: the task's defaults).
        batch: the number of environments ``B`` (capped at the number of seeds).
        checkpoint: a ``model.pt`` for a learned policy (default: the shipped one).
        keep: keep each episode's rollout (frames and step results).
        on_episode: ``(episode) → None``, called as each episode finishes (e.g. a progress bar).
        iterations: Gauss–Newton steps per estimator update (:class:`wtfg.batched.BatchedGraph`; 1: the
            EKF, which the task graphs' GTSAM smoothers match).

    Returns:
        One :class:`wtfg.episodes.Episode` per seed, in the order of ``seeds``.
    """
    from wtfg.batched import BatchedGraph
    from wtfg.episodes import Episode
    from wtfg.loop import Rollout
    from wtfg.task import get_task

    task = get_task(task)
    seeds = [int(s) for s in seeds]
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch is the number of environments, a positive integer; got {batch!r}")
    if policy not in task.policies:
        raise ValueError(f"task {task.name!r} has no policy {policy!r}; choose one of {', '.join(task.policies)}")
    if not seeds:
        return []
    configs = dict(configs or task.default_configs())
    B = min(batch, len(seeds))
    slots = [task.episodes(configs) for _ in range(B)]
    try:
        rules = [s.policy(policy, checkpoint or None) for s in slots]
        batched: dict[int, BatchedGraph] = {}  # id(built graph of slot 0) → its batched graph
        keys: dict[int, object] = {}  # those graphs, held so that their ids stay theirs
        waiting = list(enumerate(seeds))[::-1]
        running: dict[int, _Copy] = {}
        done: dict[int, Episode] = {}

        def start(b: int) -> None:
            k, seed = waiting.pop()
            eps = slots[b]
            graph = eps.graph(seed)
            key = slots[0].graph(seed)  # slot 0's graph for this seed: one batched graph per structure
            if id(key) not in batched:
                batched[id(key)] = BatchedGraph(key, batch=B, iterations=iterations)
                keys[id(key)] = key
            batched[id(key)].reset(envs=[b])
            frame = eps.driver.reset(seed)
            if hasattr(rules[b], "reset"):
                rules[b].reset(frame)
            running[b] = _Copy(seed, k, id(key), CopyView(graph), frame,
                               {n: a.zero() for n, a in graph.actions.items()}, Rollout())

        def finish(b: int) -> None:
            c = running.pop(b)
            eps, r = slots[b], c.rollout
            metrics = {k: float(v) for k, v in eps.metrics(r).items()}
            bad = [k for k, v in metrics.items() if not math.isfinite(v)]
            if bad:
                raise ValueError(f"episode of seed {c.seed}: metric(s) {', '.join(bad)} are not finite")
            ep = Episode(c.seed, metrics, eps.details(r, rules[b]), eps.trace(r, rules[b]), r if keep else None,
                         rules[b], list(r.step_times))
            done[c.index] = ep
            if on_episode is not None:
                on_episode(ep)
            if waiting:
                start(b)

        for b in range(B):
            start(b)
        t0 = time.perf_counter()
        while running:
            for key, bg in list(batched.items()):  # a reset may add a structure
                idx = sorted(b for b, c in running.items() if c.graph == key)
                if not idx:
                    continue
                copies = [running[b] for b in idx]
                ts = time.perf_counter()
                out, z = step_frames(bg, [c.frame for c in copies], idx)
                share = (time.perf_counter() - ts) / len(idx)
                for j, (b, c) in enumerate(zip(idx, copies)):
                    ts = time.perf_counter()
                    result = out.copy(j)
                    c.view._last = {n: torch.as_tensor(v[j], dtype=DTYPE) for n, v in z.items()
                                    if np.isfinite(v[j]).all()}
                    eps = slots[b]
                    if not eps.driver.done:
                        c.actions = {n: v.detach() for n, v in rules[b](c.view, result, c.actions).items()}
                    c.rollout.step_times.append(share + time.perf_counter() - ts)
                    c.rollout.frames.append(c.frame)
                    c.rollout.results.append(result)
                    c.steps += 1
                    if eps.stop(c.frame, result) or eps.driver.done or c.steps >= eps.horizon:
                        finish(b)
                    else:
                        c.frame = eps.driver.step({n: np.asarray(v.numpy(), dtype=np.float64)
                                                   for n, v in c.actions.items()})
        wall = time.perf_counter() - t0
        for ep in done.values():
            if ep.rollout is not None:
                ep.rollout.wall_time = wall
        return [done[k] for k in range(len(seeds))]
    finally:
        for s in slots:
            s.close()
