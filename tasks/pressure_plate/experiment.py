"""``wtfg run pressure-plate``: seeded episodes of a policy; summary.json, one MCAP log per episode, a PNG."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from wtfg.tasks.episodes import episodes_summary, write_summary
from wtfg.tasks.pressure_plate.driver import PressurePlateDriver
from wtfg.tasks.pressure_plate.env import PressurePlateConfig, PressurePlateEnv
from wtfg.tasks.pressure_plate.graph import GraphConfig, build_pressure_plate_graph
from wtfg.tasks.pressure_plate.metrics import EpisodeMetrics, aggregate, episode_metrics
from wtfg.tasks.pressure_plate.policies import LEARNED, POLICIES, PolicyConfig, make_policy

from wtfg.config import option


@dataclass(frozen=True)
class RunConfig:
    """What to run (each one a ``wtfg run pressure-plate`` option)."""

    policy: str = option("aicon", "aicon, expert, knn, or a learned task factor: rl, ld")
    episodes: int = option(5, "number of episodes")
    seed: int = option(0, "seed of the first episode (episode k uses seed + k)")
    demos: str = option("", "KNN: train on this demos.npz (from `wtfg demos pressure-plate`); empty: record "
                        "--knn-episodes expert episodes first")
    log: bool = option(True, "write one MCAP log per episode")
    plot: bool = option(True, "write the PNG of a representative episode")


@dataclass
class EpisodeTrace:
    """What one episode leaves for plots and tests (``robots`` ``(T, N, 2)``, ``quadrotor`` ``(T, 2)``)."""

    metrics: EpisodeMetrics
    robots: np.ndarray
    quadrotor: np.ndarray
    truth: dict
    stages: list[int] = field(default_factory=list)
    door_open: list[bool] = field(default_factory=list)
    choices: list[list] = field(default_factory=list)
    step_seconds: list[float] = field(default_factory=list)
    results: list = field(default_factory=list)
    frames: list = field(default_factory=list)


def build(env: PressurePlateConfig, graph: GraphConfig):
    """``(AiconGraph, PressurePlateNames)`` for these options."""
    g, names = build_pressure_plate_graph(env, graph)
    return g.build(), names


def run_episode(policy_name: str, seed: int, env: PressurePlateConfig | None = None,
                graph: GraphConfig | None = None, policy: PolicyConfig | None = None, *, writer=None,
                keep: bool = False, built=None, classifier=None) -> EpisodeTrace:
    """One episode: the graph steps on each frame, the policy picks the velocities, the env moves.

    Args:
        keep: keep every frame and step result in the trace (tests, demonstrations).
        built: a ``(AiconGraph, PressurePlateNames)`` pair to reuse (reset here).
        classifier: the fitted KNN classifier (policy ``knn`` only).
    """
    from wtfg.loop import log_step

    env, graph, policy = env or PressurePlateConfig(), graph or GraphConfig(), policy or PolicyConfig()
    world, names = built if built is not None else build(env, graph)
    driver = PressurePlateDriver(PressurePlateEnv(env), names)
    agent = make_policy(policy_name, names, env, policy, classifier)
    world.reset()
    frame = driver.reset(seed)
    agent.reset()
    robots, quad, stages, doors, choices, secs, results, frames = [], [], [], [], [], [], [], []
    while True:
        t0 = time.perf_counter()
        result = world.step(frame.measurements, frame.actions)
        actions = None if driver.done else agent(result)
        secs.append(time.perf_counter() - t0)
        t = frame.ground_truth
        robots.append(t["robots"])
        quad.append(t["quadrotor"])
        stages.append(int(t["stage"]))
        doors.append(bool(t["door_open"]))
        choices.append(list(agent.choices))
        if keep:
            results.append(result)
            frames.append(frame)
        if writer is not None:
            log_step(writer, frame, result)
        if actions is None:
            break
        frame = driver.step({k: v.detach().numpy() for k, v in actions.items()})
    e = driver.env
    success = e.all_at_goal()
    m = episode_metrics(env.robots, e.stages.stage, e.stages.entered_at, success, e.steps, driver.episode_return)
    return EpisodeTrace(m, np.array(robots), np.array(quad), frame.ground_truth, stages, doors, choices, secs,
                        results, frames)


def graph_from_metadata(metadata) -> object:
    """Rebuild the pressure-plate graph from a run log's metadata (used by ``wtfg replay``)."""
    options = json.loads(metadata["config"])
    return build_pressure_plate_graph(PressurePlateConfig(**options["env"]), GraphConfig(**options["graph"]))[0]


def knn_classifier(run: RunConfig, env: PressurePlateConfig, graph: GraphConfig, policy: PolicyConfig, built,
                   *, progress: bool = False):
    """The KNN classifier: fitted on ``run.demos`` if given, else on freshly recorded expert episodes."""
    from wtfg.tasks.pressure_plate.demos import fit_knn, load_demos, record_demos

    if run.demos:
        arrays = load_demos(run.demos)
    else:
        arrays = record_demos(policy.knn_episodes, 10**6, env, graph, policy, built=built, progress=progress)
    return fit_knn(arrays, policy.knn_k)


def run_pressure_plate(run: RunConfig, env: PressurePlateConfig | None = None, graph: GraphConfig | None = None,
                       policy: PolicyConfig | None = None, out: Path | None = None, *,
                       progress: bool = False) -> dict:
    """Run ``run.episodes`` seeded episodes; write ``summary.json``, MCAP logs and the PNG into ``out``."""
    from wtfg import __version__
    from wtfg.runlog import RunLogWriter

    env, graph, policy = env or PressurePlateConfig(), graph or GraphConfig(), policy or PolicyConfig()
    if run.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {run.episodes}")
    if run.policy not in POLICIES and run.policy not in LEARNED:
        raise ValueError(f"unknown pressure-plate policy '{run.policy}': "
                         f"choose one of {sorted(POLICIES) + list(LEARNED)}")
    if run.demos and not Path(run.demos).is_file():
        raise ValueError(f"--demos {run.demos}: no such file (record one with `wtfg demos pressure-plate`)")
    if policy.knn_k < 1 or policy.knn_episodes < 1:
        raise ValueError(f"--knn-k and --knn-episodes must be >= 1, got {policy.knn_k} and {policy.knn_episodes}")
    env.check()
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
    built = build(env, graph)
    classifier = None
    if run.policy == "knn":
        classifier = knn_classifier(run, env, graph, policy, built, progress=progress)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=run.episodes, unit="episode", desc=f"pressure-plate {run.policy}")
    traces, logs = [], []
    t0 = time.perf_counter()
    meta = {"task": "pressure-plate", "wtfg": __version__, "policy": run.policy,
            "graph": "wtfg.tasks.pressure_plate.experiment:graph_from_metadata",
            "config": json.dumps({"env": asdict(env), "graph": asdict(graph), "policy": asdict(policy)})}
    try:
        for k in range(run.episodes):
            seed = run.seed + k
            kw = dict(built=built, classifier=classifier)
            if out is not None and run.log:
                path = out / f"episode_{k:03d}_seed_{seed}.mcap"
                with RunLogWriter(path, metadata={**meta, "seed": str(seed)}, dt=env.dt) as writer:
                    tr = run_episode(run.policy, seed, env, graph, policy, writer=writer, **kw)
                logs.append(str(path))
            else:
                tr = run_episode(run.policy, seed, env, graph, policy, **kw)
            traces.append(tr)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(stage=tr.metrics.stage, success=tr.metrics.success)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    options = {"run": asdict(run), "env": asdict(env), "graph": asdict(graph), "policy": asdict(policy)}
    summary = episodes_summary("pressure-plate", run.policy, options, run.seed, traces, aggregate, wall)
    if out is not None:
        outputs = {"logs": logs}
        if run.plot:
            from wtfg.tasks.pressure_plate.plots import plot_episode, representative

            k = representative(traces)
            png = out / "episode.png"
            plot_episode(traces[k], png, env, title=f"{run.policy}, N = {env.robots}, seed {run.seed + k}")
            outputs["plot"] = str(png)
            outputs["plot_episode"] = k
        summary["outputs"] = outputs
        write_summary(out, summary)
    return summary
