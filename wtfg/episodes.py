"""The one episode runner of every task: :func:`play` one episode, :func:`run_episodes` a seeded batch
(``wtfg run``), :func:`record_demos` an expert's demonstrations (``wtfg demos``).

Every episode is :func:`wtfg.loop.run` on the task's :class:`wtfg.task.Episodes` hooks; episode
``k`` of a batch plays seed ``seed + k``, so the same seed gives the same result. Outputs:
``summary.json`` (per-episode metrics, their mean and std, options, timing), one MCAP log per
episode, the task's figures, and for demonstrations ``demos.npz`` (one row per step) with
``demos.json`` (what each field holds, the options).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wtfg.outdir import write_json
from wtfg.task import Episodes, Task, get_task


@dataclass
class Episode:
    """One played episode: its seed, metrics, extra details, the trace the plots need and its rollout."""

    seed: int
    metrics: dict[str, float]
    details: dict
    trace: Any
    rollout: Any
    policy: Any
    step_seconds: list[float]


def play(episodes: Episodes, policy, seed: int, *, writer=None, keep: bool = True) -> Episode:
    """One episode of ``policy`` (a name or an :data:`~wtfg.loop.ActionRule`) on the env seed ``seed``.

    ``writer``: a :class:`wtfg.runlog.RunLogWriter` for the episode's log (with the policy's messages and
    the task's :meth:`~wtfg.task.Episodes.scene` of every step). ``keep=False`` drops the
    rollout (frames and step results) once metrics and trace are taken.
    """
    from wtfg.loop import run

    if isinstance(policy, str):
        policy = episodes.policy(policy)
    graph = episodes.graph(seed)
    on_action = on_step = None
    if writer is not None:
        from wtfg.foxglove import write_scene

        def on_action(result):
            for topic, message in episodes.policy_messages(policy).items():
                writer.write(topic, result.step, message)

        def on_step(frame, result):
            write_scene(writer, frame.step, episodes.scene(frame, result))
    rollout = run(graph, episodes.driver, policy, steps=episodes.horizon, seed=seed, writer=writer,
                  stop=episodes.stop, on_reset=getattr(policy, "reset", None), on_action=on_action, on_step=on_step)
    metrics = {k: float(v) for k, v in episodes.metrics(rollout).items()}
    bad = [k for k, v in metrics.items() if not math.isfinite(v)]
    if bad:
        raise ValueError(f"episode of seed {seed}: metric(s) {', '.join(bad)} are not finite")
    return Episode(seed, metrics, episodes.details(rollout, policy), episodes.trace(rollout, policy),
                   rollout if keep else None, policy, list(rollout.step_times))


def aggregate(rows: list[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Mean and (population) std of every metric over episodes."""
    keys = list(rows[0]) if rows else []
    return {k: {"mean": float(np.mean([r[k] for r in rows])), "std": float(np.std([r[k] for r in rows]))}
            for k in keys}


def _options(episodes: Episodes, extra: Mapping) -> dict:
    return {**{g: dataclasses.asdict(c) for g, c in episodes.configs.items()}, **extra}


def run_episodes(task: Task | str, policy: str, configs: Mapping | None = None, out: Path | None = None, *,
                 episodes: int = 5, seed: int = 0, log: bool = True, plot: bool = True,
                 checkpoint: str | None = None, progress: bool = False, batch: int = 1,
                 gn_iterations: int = 1) -> dict:
    """``wtfg run``: ``episodes`` seeded episodes of ``policy``; writes ``summary.json`` (returned), logs, figures.

    Args:
        task: the task (or its name).
        policy: one of ``task.policies``.
        configs: option group → config (default: the task's defaults).
        out: output folder (``None``: nothing is written).
        episodes, seed: episode ``k`` plays seed ``seed + k``.
        log: one MCAP log per episode (``out/episode_KKK_seed_S.mcap``).
        plot: the task's figures.
        checkpoint: a ``model.pt`` for a learned policy (default: the shipped one).
        batch: ``1`` (default): the GTSAM graph, one episode after the other; ``B > 1``: ``B`` episodes at
            once on the batched torch graph (:func:`wtfg.vector.play_batched`: the same metrics, no MCAP logs).
        gn_iterations: with ``batch > 1``, Gauss–Newton steps per estimator update of the batched graph.
    """
    from wtfg import __version__

    task = get_task(task)
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    if policy not in task.policies:
        raise ValueError(f"task {task.name!r} has no policy {policy!r}; choose one of {', '.join(task.policies)}")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"--batch is the number of environments played at once, a positive integer; got {batch!r}")
    if checkpoint and policy not in task.learned:
        raise ValueError(f"--checkpoint loads a trained model; policy {policy!r} has none "
                         f"(learned policies: {', '.join(task.learned) or 'none'})")
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
    played: list[Episode] = []
    logs: list[str] = []
    bar = None
    with task.episodes(dict(configs or task.default_configs())) as eps:
        rule = eps.policy(policy, checkpoint or None)  # a bad name or checkpoint fails before any episode
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=episodes, unit="episode", desc=f"{task.name} {policy}")
        meta = {"task": task.name, "wtfg": __version__, "policy": policy, **eps.log_metadata()}
        t0 = time.perf_counter()
        try:
            if batch > 1:
                from wtfg.vector import play_batched

                def done(ep):
                    played.append(ep)
                    if bar is not None:
                        bar.update(1)

                played_batch = play_batched(task, policy, range(seed, seed + episodes), eps.configs, batch=batch,
                                            checkpoint=checkpoint, on_episode=done, iterations=gn_iterations)
                played[:] = played_batch  # in seed order
            for k in range(seed, seed + episodes) if batch == 1 else ():
                writer = None
                if out is not None and log:
                    from wtfg.runlog import RunLogWriter

                    writer = RunLogWriter(out / f"episode_{k - seed:03d}_seed_{k}.mcap",
                                          metadata={**meta, "seed": str(k)}, dt=getattr(eps, "dt", None))
                try:
                    ep = play(eps, rule, k, writer=writer, keep=False)
                finally:
                    if writer is not None:
                        writer.close()
                        logs.append(str(writer.path))
                played.append(ep)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix({task.metric: f"{np.mean([e.metrics[task.metric] for e in played]):.2f}"})
        finally:
            if bar is not None:
                bar.close()
        wall = time.perf_counter() - t0
        steps = sum(e.metrics.get("steps", 0.0) for e in played)
        summary = {
            "task": task.name, "policy": policy, "metric": task.metric,
            "options": _options(eps, {"run": {"episodes": episodes, "seed": seed, "checkpoint": checkpoint or "",
                                              "batch": batch, "gn_iterations": gn_iterations}}),
            "episodes": [{"seed": e.seed, **e.metrics, **e.details} for e in played],
            "aggregate": aggregate([e.metrics for e in played]),
            "env_steps_per_s": steps / wall if wall > 0 else float("nan"),
            "graph_step_ms_median": 1e3 * float(np.median(np.concatenate([e.step_seconds for e in played]))),
            "wall_s": wall,
        }
        if out is not None:
            outputs: dict[str, Any] = {"logs": logs}
            if plot:
                outputs.update(eps.plot(played, out))
            summary["outputs"] = outputs
            write_json(out / "summary.json", summary, default=_jsonable)
            ours = set(logs)
            for stale in out.glob("episode_*_seed_*.mcap*"):  # an earlier run's logs would pass for this one's
                if str(stale) not in ours:
                    stale.unlink()
    return summary


def record_demos(task: Task | str, configs: Mapping | None = None, out: Path | None = None, *,
                 episodes: int | None = None, seed: int | None = None, progress: bool = False,
                 on_episode=None) -> dict[str, np.ndarray]:
    """``wtfg demos``: the task's expert demonstrations, one row per step; returns the arrays.

    Writes ``out/demos.npz`` and ``out/demos.json`` (fields, expert, options, row count and the
    task's own summary facts). ``on_episode(episode)`` is called after each (e.g. progress).
    """
    task = get_task(task)
    if task.demos is None:
        raise ValueError(f"task {task.name!r} records no demonstrations")
    spec = task.demos
    episodes = spec.episodes if episodes is None else episodes
    seed = spec.seed if seed is None else seed
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    rows: dict[str, list] = {k: [] for k in spec.fields}
    successes = []
    with task.episodes(dict(configs or task.default_configs())) as eps:
        rule = eps.policy(spec.policy)
        it = range(episodes)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, unit="episode", desc=f"{task.name} demos")
        for k in it:
            ep = play(eps, rule, seed + k)
            for name, values in eps.demo_rows(k, ep.rollout, rule).items():
                if name not in rows:
                    raise KeyError(f"{type(eps).__name__}.demo_rows gave field {name!r}, not one of {list(rows)}")
                rows[name].extend(values)
            successes.append(ep.metrics.get(task.metric, float("nan")))
            if on_episode is not None:
                on_episode(ep)
        arrays = {k: np.asarray(v) for k, v in rows.items()}
        lengths = {k: len(v) for k, v in arrays.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"{type(eps).__name__}.demo_rows gave fields of different lengths: {lengths}")
        if out is not None:
            out = Path(out)
            out.mkdir(parents=True, exist_ok=True)
            tmp = out / "demos.tmp.npz"
            np.savez_compressed(tmp, **arrays)
            tmp.replace(out / "demos.npz")
            meta = {"task": task.name, "expert": spec.expert or spec.policy, "fields": dict(spec.fields),
                    "rows": int(next(iter(lengths.values()), 0)), "episodes": episodes, "seed": seed,
                    task.metric: float(np.mean(successes)), **eps.demo_summary(arrays),
                    "options": _options(eps, {})}
            write_json(out / "demos.json", meta, default=_jsonable)
    return arrays


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return list(v)
