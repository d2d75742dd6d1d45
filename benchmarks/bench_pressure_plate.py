"""Speed of the pressure-plate task: env steps/s per policy, graph step time vs the number of robots.

Run ``python benchmarks/bench_pressure_plate.py`` (a few minutes on a 2-core machine) or see
``--help``. Timings are taken with ``torch.set_num_threads(1)`` (small tensors: a second thread
only contends) and, on the development machine, on 2 cores shared with other work: compare rows
of one invocation, and rerun before trusting a difference under ~20 %.

Tables:

1. **env steps/s per policy** — whole closed-loop episodes (env + graph + gradient paths +
   policy) of AICON, the expert and KNN (trained on ``--knn-episodes`` expert episodes first, not
   timed) with ``--robots`` robots, and the bare environment under random actions (no graph).
2. **graph step vs robots** — for N = ``--sizes``: one expert-driven rollout of ``--steps``
   steps is fed to two fresh graphs in lockstep: median ms of ``step(gradients=False)`` (GTSAM
   estimation) and of ``step(gradients=True)`` (estimation + torch twin + path gradients), with
   the graph's estimator and path counts. Best of ``--repeat`` runs, sizes in turn.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def env_rates(robots: int, episodes: int, seed: int, knn_episodes: int) -> list[tuple[str, float, float, float]]:
    """``(policy, env steps/s, mean stage fraction, success rate)`` rows, plus the bare environment."""
    from wtfg.tasks.pressure_plate.config import GraphConfig, PolicyConfig, PressurePlateConfig
    from wtfg.tasks.pressure_plate.env import PressurePlateEnv
    from wtfg.tasks.pressure_plate.episodes import PressurePlateEpisodes
    from wtfg.tasks.pressure_plate.policies import POLICIES

    from wtfg.episodes import play

    env = PressurePlateConfig(robots=robots)
    configs = {"env": env, "graph": GraphConfig(), "policy": PolicyConfig(knn_episodes=knn_episodes)}
    rows = []
    with PressurePlateEpisodes(configs) as eps:
        eps.knn_classifier()  # fitted on the expert's episodes first, not timed
        for name in POLICIES:
            rule = eps.policy(name)
            steps, t0, frac, ok = 0, time.perf_counter(), [], []
            for k in range(episodes):
                m = play(eps, rule, seed + k, keep=False).metrics
                steps += m["steps"]
                frac.append(m["stage_fraction"])
                ok.append(m["success"])
            rows.append((name, steps / (time.perf_counter() - t0), float(np.mean(frac)), float(np.mean(ok))))
    e = PressurePlateEnv(env)
    rng = np.random.default_rng(seed)
    e.reset(seed=seed)
    n, t0 = 0, time.perf_counter()
    while n < 2000:
        if e.finished:
            e.reset()
        e.step({a: rng.uniform(-0.5, 0.5, 2) for a in e.possible_agents})
        n += 1
    rows.append(("(env only, random actions)", n / (time.perf_counter() - t0), float("nan"), float("nan")))
    return rows


def graph_times(sizes, steps: int, repeat: int, seed: int) -> dict[int, dict]:
    """Per N: median ms of estimation and of estimation + paths (best of ``repeat``), and the counts."""
    from wtfg.tasks.pressure_plate.config import GraphConfig, PolicyConfig, PressurePlateConfig
    from wtfg.tasks.pressure_plate.episodes import PressurePlateEpisodes
    from wtfg.tasks.pressure_plate.graph import build_pressure_plate_graph

    from wtfg.episodes import play

    frames = {}
    for n in sizes:
        env = PressurePlateConfig(robots=n, max_steps=steps)
        with PressurePlateEpisodes({"env": env, "graph": GraphConfig(), "policy": PolicyConfig()}) as eps:
            frames[n] = play(eps, "expert", seed).rollout.frames
    best = {n: {"estimate": np.inf, "paths": np.inf} for n in sizes}
    for _ in range(repeat):
        for n in sizes:
            env = PressurePlateConfig(robots=n)
            a = build_pressure_plate_graph(env, GraphConfig())[0].build()
            b = build_pressure_plate_graph(env, GraphConfig())[0].build()
            te, tp = [], []
            for f in frames[n]:
                t0 = time.perf_counter()
                a.step(f.measurements, f.actions, gradients=False)
                t1 = time.perf_counter()
                b.step(f.measurements, f.actions, gradients=True)
                t2 = time.perf_counter()
                te.append(t1 - t0)
                tp.append(t2 - t1)
            best[n]["estimate"] = min(best[n]["estimate"], 1e3 * float(np.median(te)))
            best[n]["paths"] = min(best[n]["paths"], 1e3 * float(np.median(tp)))
            s = b.structure
            best[n]["counts"] = (len(s.estimators), len(s.interconnections), len(s.goals), len(b.paths))
    return best


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, default=3, help="ground robots for table 1 (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=2, help="episodes per policy in table 1 (default: %(default)s)")
    p.add_argument("--knn-episodes", type=int, default=2, help="expert episodes KNN trains on (default: %(default)s)")
    p.add_argument("--sizes", type=int, nargs="+", default=[2, 3, 4, 6], help="N for table 2 (default: 2 3 4 6)")
    p.add_argument("--steps", type=int, default=40, help="steps per rollout in table 2 (default: %(default)s)")
    p.add_argument("--repeat", type=int, default=2, help="best of this many runs in table 2 (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print("pressure-plate benchmark (torch 1 thread; timings on a shared 2-core machine: compare rows of one run)")
    print(f"\n1. env steps/s per policy, N = {args.robots}, {args.episodes} episodes each (closed loop)")
    print(f"{'policy':<28}{'env steps/s':>12}{'stage frac':>12}{'success':>9}")
    for name, rate, frac, ok in env_rates(args.robots, args.episodes, args.seed, args.knn_episodes):
        print(f"{name:<28}{rate:>12.1f}{frac:>12.2f}{ok:>9.2f}")
    print(f"\n2. graph step vs robots ({args.steps} expert-driven steps, median, best of {args.repeat})")
    print(f"{'N':>3}{'estimators':>12}{'ics':>6}{'goals':>7}{'paths':>7}{'estimate ms':>13}{'+paths ms':>11}"
          f"{'steps/s':>9}")
    for n, r in graph_times(args.sizes, args.steps, args.repeat, args.seed).items():
        e, i, g, pth = r["counts"]
        print(f"{n:>3}{e:>12}{i:>6}{g:>7}{pth:>7}{r['estimate']:>13.1f}{r['paths']:>11.1f}{1e3 / r['paths']:>9.1f}")


if __name__ == "__main__":
    main()
