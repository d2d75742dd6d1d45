"""``wtfg run search``: seeded episodes of a policy; summary.json, one MCAP log per episode, a PNG."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from wtfg.tasks.episodes import episodes_summary, write_summary
from wtfg.tasks.search.driver import SearchDriver
from wtfg.tasks.search.env import SearchConfig, SearchEnv
from wtfg.tasks.search.graph import GraphConfig, build_search_graph
from wtfg.tasks.search.metrics import EpisodeMetrics, aggregate, episode_metrics
from wtfg.tasks.search.policies import PolicyConfig, make_policy

from wtfg.config import option


@dataclass(frozen=True)
class RunConfig:
    """What to run (each one a ``wtfg run search`` option)."""

    policy: str = option("aicon", "aicon, max-grad, tsp-planner, tsp-optimum, seen-oracle, or a learned task "
                         "factor: rl, ld")
    episodes: int = option(5, "number of episodes")
    seed: int = option(0, "seed of the first episode (episode k uses seed + k)")
    log: bool = option(True, "write one MCAP log per episode")
    plot: bool = option(True, "write the PNG of a representative episode")


@dataclass
class EpisodeTrace:
    """What one episode leaves for plots and tests."""

    metrics: EpisodeMetrics
    quadrotor: np.ndarray
    ground: np.ndarray
    targets: np.ndarray
    obstacles: np.ndarray
    occupancy: np.ndarray
    map_entropy: list[float] = field(default_factory=list)
    choices: list[str | None] = field(default_factory=list)
    step_seconds: list[float] = field(default_factory=list)
    results: list = field(default_factory=list)
    frames: list = field(default_factory=list)


def run_episode(policy_name: str, seed: int, env: SearchConfig | None = None, graph: GraphConfig | None = None,
                policy: PolicyConfig | None = None, *, writer=None, keep: bool = False,
                built=None) -> EpisodeTrace:
    """One episode: the graph steps on each frame, the policy picks the velocities, the env moves.

    Args:
        keep: keep every frame and step result in the trace (tests).
        built: a ``(AiconGraph, SearchNames)`` pair to reuse (reset here) instead of building one.
    """
    from wtfg.loop import log_step

    env, graph, policy = env or SearchConfig(), graph or GraphConfig(), policy or PolicyConfig()
    world, names = built if built is not None else _build(env, graph)
    driver = SearchDriver(SearchEnv(env), names)
    agent = make_policy(policy_name, names, env, policy)
    world.reset()
    frame = driver.reset(seed)
    agent.reset(frame)
    quad, ground, entropy, choices, secs = [], [], [], [], []
    results, frames = [], []
    while True:
        t0 = time.perf_counter()
        result = world.step(frame.measurements, frame.actions)
        actions = None if driver.done else agent(frame, result)
        secs.append(time.perf_counter() - t0)
        quad.append(frame.ground_truth["quadrotor"])
        ground.append(frame.ground_truth["ground_robot"])
        entropy.append(result.goal_costs[names.map_goal])
        choices.append(agent.choice)
        if keep:
            results.append(result)
            frames.append(frame)
        if writer is not None:
            log_step(writer, frame, result)
        if actions is None:
            break
        frame = driver.step({k: v.detach().numpy() for k, v in actions.items()})
    m = episode_metrics(driver.collected_at, driver.env.steps, env.max_steps, driver.episode_return)
    occ = torch.cat([result.beliefs[b].mean for b in names.occupancy])
    t = frame.ground_truth
    return EpisodeTrace(m, np.array(quad), np.array(ground), np.asarray(t["targets"]), np.asarray(t["obstacles"]),
                        occ.numpy().reshape(env.grid, env.grid), entropy, choices, secs, results, frames)


def graph_from_metadata(metadata) -> object:
    """Rebuild the search graph from a run log's metadata (used by ``wtfg replay``)."""
    options = json.loads(metadata["config"])
    return build_search_graph(SearchConfig(**options["env"]), GraphConfig(**options["graph"]))[0]


def _build(env: SearchConfig, graph: GraphConfig):
    g, names = build_search_graph(env, graph)
    return g.build(), names


def run_search(run: RunConfig, env: SearchConfig | None = None, graph: GraphConfig | None = None,
               policy: PolicyConfig | None = None, out: Path | None = None, *, progress: bool = False) -> dict:
    """Run ``run.episodes`` seeded episodes; write ``summary.json``, MCAP logs and the PNG into ``out``."""
    from wtfg import __version__
    from wtfg.runlog import RunLogWriter

    env, graph, policy = env or SearchConfig(), graph or GraphConfig(), policy or PolicyConfig()
    if run.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {run.episodes}")
    env.check()
    make_policy(run.policy, build_search_graph(env, graph)[1], env, policy)  # unknown names fail before any work
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
    built = _build(env, graph)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=run.episodes, unit="episode", desc=f"search {run.policy}")
    traces, logs = [], []
    t0 = time.perf_counter()
    meta = {"task": "search", "wtfg": __version__, "policy": run.policy,
            "graph": "wtfg.tasks.search.experiment:graph_from_metadata",
            "config": json.dumps({"env": asdict(env), "graph": asdict(graph), "policy": asdict(policy)})}
    try:
        for k in range(run.episodes):
            seed = run.seed + k
            if out is not None and run.log:
                path = out / f"episode_{k:03d}_seed_{seed}.mcap"
                with RunLogWriter(path, metadata={**meta, "seed": str(seed)}, dt=env.dt) as writer:
                    tr = run_episode(run.policy, seed, env, graph, policy, writer=writer, built=built)
                logs.append(str(path))
            else:
                tr = run_episode(run.policy, seed, env, graph, policy, built=built)
            traces.append(tr)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(eff=f"{tr.metrics.efficiency:.2f}", found=f"{tr.metrics.found}/{env.targets}")
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    options = {"run": asdict(run), "env": asdict(env), "graph": asdict(graph), "policy": asdict(policy)}
    summary = episodes_summary("search", run.policy, options, run.seed, traces, aggregate, wall)
    if out is not None:
        outputs = {"logs": logs}
        if run.plot:
            from wtfg.tasks.search.plots import plot_episode, representative

            k = representative(traces)
            png = out / "episode.png"
            plot_episode(traces[k], png, title=f"{run.policy}, seed {run.seed + k}", max_steps=env.max_steps)
            outputs["plot"] = str(png)
            outputs["plot_episode"] = k
        summary["outputs"] = outputs
        write_summary(out, summary)
    return summary
