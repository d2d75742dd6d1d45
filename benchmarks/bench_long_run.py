"""Long runs stay bounded: time per step and memory over 10,000 control steps of the demo graph.

Prints, per window of steps, the median time per control step (GTSAM estimation + gradient
paths) and the process's resident memory, so growth in either shows as a trend down the table.
Torch runs on one thread (small tensors; more threads only add contention on 2 cores).

    python benchmarks/bench_long_run.py --steps 10000 --window 1000
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import torch


def rss_mib() -> float:
    """Current resident set size in MiB (from /proc; falls back to the peak)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * resource.getpagesize() / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10_000, help="control steps (default: %(default)s)")
    parser.add_argument("--window", type=int, default=1_000, help="steps per table row (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from wtfg.tasks.demo.point_robot import DemoConfig, PointRobotWorld, build_graph

    from wtfg.rules import Steepest

    config = DemoConfig(steps=args.steps + 1, seed=args.seed)
    graph = build_graph(config).build()
    world = PointRobotWorld(config)
    rule = Steepest(config.gain)
    frame = world.reset(args.seed)
    actions: dict = {}
    times: list[float] = []
    print(f"demo graph ({graph}), {args.steps} steps, torch threads 1")
    print(f"{'steps':>13}  {'median ms/step':>14}  {'p95 ms/step':>11}  {'RSS MiB':>8}  {'factors':>7}  {'slots':>5}")
    for k in range(args.steps):
        t0 = time.perf_counter()
        result = graph.step(frame.measurements, frame.actions)
        actions = rule(graph, result, actions)
        times.append(time.perf_counter() - t0)
        if k % 500 == 250:  # keep the robot moving: a new target now and then
            world.target = world.target + np.array([0.5, -0.3])
        frame = world.step({n: v.numpy() for n, v in actions.items()})
        if (k + 1) % args.window == 0:
            w = np.array(times[-args.window:]) * 1e3
            est = max(graph.estimators.values(), key=lambda e: e.factor_slots)
            print(f"{k + 2 - args.window:>6}-{k + 1:<6}  {np.median(w):>14.3f}  {np.percentile(w, 95):>11.3f}  "
                  f"{rss_mib():>8.1f}  {est.factor_count:>7}  {est.factor_slots:>5}")


if __name__ == "__main__":
    main()
