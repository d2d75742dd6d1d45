"""Speed of the search task: env steps/s per policy, graph step time vs targets, map layouts.

Run ``python benchmarks/bench_search.py`` (a few minutes on a 2-core machine) or see ``--help``.
Timings are taken with ``torch.set_num_threads(1)`` (small tensors: a second thread only
contends) and, on the development machine, on 2 cores shared with other work: compare rows of
one invocation, and rerun before trusting a difference under ~20 %.

Tables:

1. **env steps/s per policy** — whole closed-loop episodes (env + graph + gradient paths +
   policy), ``--episodes`` seeded episodes with ``--targets`` targets, and the bare environment
   under random actions (no graph) for reference.
2. **graph step vs targets** — one recorded Max-Grad episode per target count is replayed into
   two fresh graphs in lockstep: median ms of ``step(gradients=False)`` (GTSAM estimation) and of
   ``step(gradients=True)`` (estimation + torch twin + path gradients); the difference is the
   cost of the paths. Each target adds two estimators and four paths: a flat µs/estimator and
   steady per-target increments mean linear growth. Best of ``--repeat`` runs, sizes in turn.
3. **occupancy map layouts** — the quadrotor's localisation + mapping alone, with the ``G²``
   cells split into estimators of ``block_cells`` cells (1: one estimator per cell; ``G²``: one
   estimator for the whole grid): median ms of the estimation per step.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from wtfg.episodes import play


def _median_ms(xs) -> float:
    return 1e3 * float(np.median(xs))


def _episodes(env):
    """The search task's episodes on the world ``env`` (the task's other options at their defaults)."""
    from wtfg.tasks.search.task import TASK

    return TASK.episodes({**TASK.default_configs(), "env": env})


def _frames(env, seed: int):
    """The frames of one max-grad episode on ``env``."""
    with _episodes(env) as eps:
        return play(eps, "max-grad", seed).rollout.frames


def env_rates(targets: int, episodes: int, seed: int) -> list[tuple[str, float, float]]:
    from wtfg.tasks.search.env import GROUND, QUADROTOR, SearchConfig, SearchEnv
    from wtfg.tasks.search.policies import POLICIES

    env = SearchConfig(targets=targets)
    rows = []
    for name in POLICIES:
        with _episodes(env) as eps:
            policy = eps.policy(name)
            steps, t0, eff = 0, time.perf_counter(), []
            for k in range(episodes):
                m = play(eps, policy, seed + k, keep=False).metrics
                steps += m["steps"]
                eff.append(m["efficiency"])
        rows.append((name, steps / (time.perf_counter() - t0), float(np.mean(eff))))
    e = SearchEnv(env)
    rng = np.random.default_rng(seed)
    e.reset(seed=seed)
    n, t0 = 0, time.perf_counter()
    while n < 2000:
        if e.finished:
            e.reset()
        e.step({QUADROTOR: rng.uniform(-0.6, 0.6, 2), GROUND: rng.uniform(-0.3, 0.3, 2)})
        n += 1
    rows.append(("env only (random actions)", n / (time.perf_counter() - t0), float("nan")))
    return rows


def graph_costs(target_counts, steps: int, seed: int, repeat: int):
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.graph import build_search_graph

    recorded = {}
    for M in target_counts:
        env = SearchConfig(targets=M, max_steps=steps)
        recorded[M] = (env, _frames(env, seed))
    best: dict[int, tuple] = {}
    for _ in range(repeat):  # the sizes take turns, so a burst of load on the shared machine hits them all
        for M, (env, frames) in recorded.items():
            a, b = (build_search_graph(env)[0].build() for _ in range(2))
            est, full = [], []
            for f in frames:
                t0 = time.perf_counter()
                a.step(f.measurements, f.actions, gradients=False)
                t1 = time.perf_counter()
                b.step(f.measurements, f.actions, gradients=True)
                t2 = time.perf_counter()
                est.append(t1 - t0)
                full.append(t2 - t1)
            row = (M, len(a.estimators), len(b.paths), len(frames), _median_ms(est), _median_ms(full))
            if M not in best or row[5] < best[M][5]:
                best[M] = row
    return [best[M] for M in target_counts]


def map_layouts(blocks, steps: int, seed: int):
    from wtfg.tasks.planar import builders
    from wtfg.tasks.search.env import SearchConfig

    from wtfg.graph import Graph

    env = SearchConfig(targets=3, max_steps=steps)
    frames = _frames(env, seed)
    rows = []
    for bc in blocks:
        g = Graph()
        builders.add_localisation(g, "drone", action="drone_velocity", sensor="drone_position", dt=env.dt,
                                  speed=env.drone_speed, sensor_std=env.sensor_noise)
        builders.add_occupancy_mapping(g, position="drone", action="drone_velocity", dt=env.dt, low=-1.0, high=1.0,
                                       size=env.grid, reach=env.drone_radius, block_cells=bc)
        world = g.build()
        keep = {"drone_position", "map_seen", "map_values"}
        times = []
        for f in frames:
            z = {k: v for k, v in f.measurements.items() if k in keep}
            u = {k: v for k, v in f.actions.items() if k == "drone_velocity"}
            t0 = time.perf_counter()
            world.step(z, u, gradients=False)
            times.append(time.perf_counter() - t0)
        rows.append((bc, len(world.estimators) - 2, _median_ms(times)))
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--targets", type=int, default=5, help="targets for the per-policy table (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=3, help="episodes per policy (default: %(default)s)")
    p.add_argument("--sizes", type=int, nargs="+", default=[2, 5, 10], help="target counts (default: 2 5 10)")
    p.add_argument("--steps", type=int, default=150, help="steps per recorded episode (default: %(default)s)")
    p.add_argument("--blocks", type=int, nargs="+", default=[1, 10, 25, 50, 100],
                   help="cells per occupancy estimator (default: 1 10 25 50 100)")
    p.add_argument("--repeat", type=int, default=3, help="best of this many runs per size (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print("search benchmarks (torch 1 thread; timings on a shared 2-core machine vary by up to ~20 %)\n")
    print(f"1. closed-loop env steps/s, {args.targets} targets, {args.episodes} episodes per policy")
    print(f"   {'policy':<28}{'steps/s':>10}{'efficiency':>12}")
    for name, rate, eff in env_rates(args.targets, args.episodes, args.seed):
        print(f"   {name:<28}{rate:>10.1f}{eff:>12.3f}")
    print(f"\n2. graph step vs targets (median over one recorded Max-Grad episode of <= {args.steps} steps, "
          f"best of {args.repeat})")
    print(f"   {'targets':>7}{'estimators':>11}{'paths':>7}{'steps':>7}{'estimation ms':>15}{'+paths ms':>11}"
          f"{'total ms':>10}{'µs/estimator':>14}{'Δ ms/target':>13}")
    prev = None
    for M, E, P, S, est, full in graph_costs(args.sizes, args.steps, args.seed, args.repeat):
        slope = "" if prev is None else f"{(full - prev[1]) / (M - prev[0]):.2f}"
        print(f"   {M:>7}{E:>11}{P:>7}{S:>7}{est:>15.2f}{full - est:>11.2f}{full:>10.2f}{1e3 * full / E:>14.0f}"
              f"{slope:>13}")
        prev = (M, full)
    print(f"\n3. occupancy map layouts ({10 * 10} cells): drone localisation + mapping, estimation only")
    print(f"   {'cells/estimator':>15}{'estimators':>11}{'ms/step':>9}")
    for bc, n, ms in map_layouts(args.blocks, args.steps, args.seed):
        print(f"   {bc:>15}{n:>11}{ms:>9.2f}")


if __name__ == "__main__":
    main()
