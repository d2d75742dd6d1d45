"""Estimator consistency on recorded search runs (the task's part of :mod:`wtfg.consistency`).

What the search task adds to the generic checks: the true state of each position estimator at a
frame (from the ground truth :class:`wtfg.tasks.search.driver.SearchDriver` logs), the std of the
Gaussian noise the environment put on each sensor, and loading the logs ``wtfg run search`` writes.

The estimators checked are the positions: the quadrotor ``drone``, the ground robot ``ground``,
the drone-side world estimate of each target ``target_i`` (fed by the sightings) and the ground
robot's own-frame estimate ``rel_target_i`` (tied to those and fed by LiDAR fixes). The perturbed
sensors are the ones with Gaussian noise: ``drone_position``, ``ground_position`` and the
``target_i_sighting``; the LiDAR fixes (a ray-cast, 30° bins: a deterministic error) and the grid
sensor are fed as recorded.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from wtfg.tasks.search.env import SearchConfig
from wtfg.tasks.search.graph import GraphConfig, SearchNames, build_search_graph

from wtfg.consistency import Setting, TruthFn, consistency_table, settings_grid
from wtfg.drivers import Frame
from wtfg.graph import Graph


def search_truth(names: SearchNames, *, discovered_only: bool = False) -> TruthFn:
    """The true state of the position estimators at a frame (positions in metres, world frame;
    ``rel_target_i`` is the target's offset from the ground robot, which does not rotate).

    ``discovered_only``: give a target's truth (both of its estimators) only from the step the
    quadrotor first sights it, so the statistics leave out the estimates that rest on the prior.
    """

    def truth(frame: Frame) -> dict[str, np.ndarray]:
        g = frame.ground_truth
        targets, ground = np.asarray(g["targets"], dtype=float), np.asarray(g["ground_robot"], dtype=float)
        seen = np.asarray(g["discovered"], dtype=float) > 0.5
        out = {names.drone: np.asarray(g["quadrotor"], dtype=float), names.ground: ground}
        for i, (t, r) in enumerate(zip(names.targets, names.relatives)):
            if discovered_only and not seen[i]:
                continue
            out[t] = targets[i]
            out[r] = targets[i] - ground
        return out

    return truth


def estimator_groups(names: SearchNames) -> dict[str, str]:
    """``{estimator: group}``: ``drone``, ``ground``, ``target`` (world) and ``target, ground frame``."""
    groups = {names.drone: "drone", names.ground: "ground"}
    groups.update({t: "target" for t in names.targets})
    groups.update({r: "target, ground frame" for r in names.relatives})
    return groups


def sensor_noise(env: SearchConfig, names: SearchNames) -> dict[str, float]:
    """``{sensor: std [m]}`` of the Gaussian noise :class:`wtfg.tasks.search.env.SearchEnv` adds."""
    noise = {"drone_position": env.sensor_noise, "ground_position": env.ground_noise}
    noise.update({f"{t}_sighting": env.sensor_noise for t in names.targets})
    return noise


def ideal_readings(names: SearchNames):
    """The noiseless value of each Gaussian-noise sensor at a frame (from its ground truth): the
    positions of the quadrotor and the ground robot, and each sighted target's offset from the
    quadrotor (``wtfg.consistency.IdealFn``, for Monte-Carlo replicates with fresh noise)."""

    def ideal(frame: Frame) -> dict[str, np.ndarray]:
        g = frame.ground_truth
        quad = np.asarray(g["quadrotor"], dtype=float)
        targets = np.asarray(g["targets"], dtype=float)
        out = {"drone_position": quad, "ground_position": np.asarray(g["ground_robot"], dtype=float)}
        out.update({f"{t}_sighting": targets[i] - quad for i, t in enumerate(names.targets)})
        return out

    return ideal


def record_runs(out: str | Path, *, episodes: int = 3, seed: int = 0, policy: str = "aicon",
                env: SearchConfig | None = None, progress: bool = False) -> list[Path]:
    """Run ``episodes`` seeded episodes (``wtfg run search``) and return their MCAP logs."""
    from wtfg.tasks.search.task import TASK

    from wtfg.episodes import run_episodes

    configs = {**TASK.default_configs(), **({"env": env} if env is not None else {})}
    s = run_episodes(TASK, policy, configs, Path(out), episodes=episodes, seed=seed, log=True, plot=False,
                     progress=progress)
    return [Path(p) for p in s["outputs"]["logs"]]


def load_runs(logs: str | Path | Sequence[str | Path], graph_options: Mapping[str, object] | None = None
              ) -> tuple[Graph, SearchNames, SearchConfig, list[list[Frame]]]:
    """The graph builder, names, environment and recorded frames of search run logs.

    Args:
        logs: a folder of ``*.mcap`` logs (as ``wtfg run search --out`` writes) or the log files.
            All must come from the same environment and graph options.
        graph_options: :class:`GraphConfig` fields to change from the recorded ones (e.g. the process
            noise, ``cross_covariances``): the estimators re-run on the recorded readings and actions.
    """
    from wtfg.drivers import ReplayDriver
    from wtfg.runlog import RunLogReader

    if isinstance(logs, (str, Path)):
        folder = Path(logs)
        if not folder.exists():
            raise FileNotFoundError(f"{folder} does not exist: record runs first (wtfg run search --out {folder})")
        paths = sorted(folder.glob("*.mcap")) if folder.is_dir() else [folder]
    else:
        paths = [Path(p) for p in logs]
    if not paths:
        raise ValueError(f"no *.mcap run logs in {logs}: record runs first (wtfg run search --out DIR)")
    configs = set()
    for p in paths:
        meta = RunLogReader(p).metadata
        if meta.get("task") != "search" or "config" not in meta:
            raise ValueError(f"{p} is not a search run log (its metadata has task {meta.get('task')!r})")
        options = json.loads(meta["config"])
        configs.add(json.dumps({"env": options["env"], "graph": options["graph"]}, sort_keys=True))
    if len(configs) > 1:
        raise ValueError(f"the logs {[str(p) for p in paths]} were recorded with different environment or graph "
                         "options; check them one group at a time")
    options = json.loads(configs.pop())
    env = SearchConfig(**options["env"])
    unknown = sorted(set(graph_options or {}) - set(GraphConfig.__dataclass_fields__))
    if unknown:
        raise ValueError(f"load_runs: {unknown} are not search graph options; they are "
                         f"{sorted(GraphConfig.__dataclass_fields__)}")
    graph, names = build_search_graph(env, GraphConfig(**{**options["graph"], **(graph_options or {})}))
    return graph, names, env, [list(ReplayDriver(p).frames()) for p in paths]


def search_consistency(logs, *, noise_scales: Sequence[float] = (1.0,), dropouts: Sequence[float] = (0.0,),
                       assumed_scales: Sequence[float | None] = (None,), settings: Sequence[Setting] | None = None,
                       by: str = "estimator", discovered_only: bool = False, seed: int = 0,
                       replicates: int = 1, graph_options: Mapping[str, object] | None = None,
                       progress: bool = False) -> list[dict]:
    """Accuracy, NEES and NIS of the search graph's position estimators on recorded runs.

    Args:
        logs: see :func:`load_runs`.
        noise_scales, dropouts, assumed_scales: the settings grid (:func:`wtfg.consistency.settings_grid`),
            unless ``settings`` is given.
        by: ``"estimator"``: one row per estimator; ``"group"``: the estimators of each group
            (:func:`estimator_groups`) pooled into one row.
        discovered_only: judge the target estimates only once the target was sighted
            (:func:`search_truth`; the NIS still counts every innovation).
        seed: seeds the extra noise and the dropout.
        replicates: with more than one, each recorded run is re-run that many times with fresh sensor
            noise on its true readings (:func:`ideal_readings`): Monte-Carlo runs, whose run-level
            NEES interval (``nees_mc_*``) is the one that holds for time-averaged NEES.
        graph_options: see :func:`load_runs`.

    Returns:
        the rows of :func:`wtfg.consistency.consistency_table`, each with its ``group``.
    """
    if by not in ("estimator", "group"):
        raise ValueError(f"search_consistency: by must be 'estimator' or 'group', got {by!r}")
    graph, names, env, runs = load_runs(logs, graph_options)
    settings = settings_grid(noise_scales, dropouts, assumed_scales) if settings is None else list(settings)
    groups = estimator_groups(names)
    pooled = None
    if by == "group":
        pooled = {g: [n for n, k in groups.items() if k == g] for g in dict.fromkeys(groups.values())}
    rows = consistency_table(graph, runs, search_truth(names, discovered_only=discovered_only),
                             sensor_noise(env, names), settings,
                             estimators=list(groups), groups=pooled, seed=seed, progress=progress,
                             ideal=ideal_readings(names) if replicates > 1 else None, replicates=replicates)
    return [{"group": groups.get(r["estimator"], r["estimator"]), **r} for r in rows]


def estimate_search(logs, out: str | Path, *, noise_scales: Sequence[float] = (1.0, 2.0, 4.0),
                    dropouts: Sequence[float] = (0.0, 0.5, 0.8), assumed_scales: Sequence[float | None] = (None, 1.0),
                    by: str = "group", discovered_only: bool = False, seed: int = 0, replicates: int = 1,
                    graph_options: Mapping[str, object] | None = None, progress: bool = False) -> dict:
    """The consistency sweep of :func:`search_consistency`, written to ``out``.

    Writes ``consistency.json`` (the options and the rows), ``consistency.csv`` (the rows) and
    ``consistency.png`` (:func:`wtfg.consistency.plot_sweep`). Returns the JSON content.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from wtfg.consistency import plot_sweep
    from wtfg.evaluation import write_table

    rows = search_consistency(logs, noise_scales=noise_scales, dropouts=dropouts, assumed_scales=assumed_scales,
                              by=by, discovered_only=discovered_only, seed=seed, replicates=replicates,
                              graph_options=graph_options, progress=progress)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"task": "search", "logs": str(logs) if isinstance(logs, (str, Path)) else [str(p) for p in logs],
               "options": {"noise_scales": list(noise_scales), "dropouts": list(dropouts),
                           "assumed_scales": list(assumed_scales), "by": by, "discovered_only": discovered_only,
                           "seed": seed, "replicates": replicates, "graph_options": dict(graph_options or {})},
               "rows": rows,
               "outputs": {k: str(out / f"consistency.{k}") for k in ("json", "csv", "png")}}
    (out / "consistency.json").write_text(json.dumps(summary, indent=2))
    write_table(out / "consistency.csv", rows)
    plt.close(plot_sweep(rows, out / "consistency.png"))
    return summary
