"""Cost of the handover: robosuite env steps/s, the graph's control step, candidates and controller.

Run ``python benchmarks/bench_handover.py`` (about a minute on a 2-core machine) or see ``--help``.

It resets the handover environment (one reference obstacle, seed 0) and runs the scripted expert
for ``--steps`` steps (the expert moves the arms through pick-up, carry and transfer, so every
estimator and gradient path is exercised), timing with ``time.perf_counter``:

- **env step**: ``HandoverEnv.step`` alone (robosuite + MuJoCo, OSC controllers, contact forces);
- **sensors**: the driver's measurements (Panda forward kinematics of both arms);
- **graph step**: ``AiconGraph.step(..., gradients=True)``: 13 GTSAM estimators, the torch twin
  and all 14 gradient paths;
- **candidates + controller**: both arms' seven candidate directions, steepest choice and command.

Each row prints the median and 90th percentile per step and the implied rate. torch runs with one
intra-op thread (``torch.set_num_threads(1)``); tiny tensors only pay for more. Timings taken on the
shared 2-core development machine vary with the other processes on it: compare rows of one run.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=150, help="control steps to time (default: %(default)s)")
    p.add_argument("--obstacles", type=int, default=1, help="active boxes 1-4 (default: %(default)s)")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    logging.getLogger("robosuite").setLevel(logging.ERROR)
    from wtfg.tasks.handover.candidates import arm_candidates
    from wtfg.tasks.handover.controller import HandoverController
    from wtfg.tasks.handover.driver import HandoverDriver
    from wtfg.tasks.handover.env import EnvConfig, HandoverEnv
    from wtfg.tasks.handover.graph import build_graph
    from wtfg.tasks.handover.policies import ExpertPolicy

    t0 = time.perf_counter()
    env = HandoverEnv(EnvConfig(obstacles=args.obstacles))
    driver = HandoverDriver(env)
    expert = ExpertPolicy(driver)
    frame = driver.reset(0)
    expert.reset(frame)
    build_env = time.perf_counter() - t0
    t0 = time.perf_counter()
    graph = build_graph().build()
    build_graph_s = time.perf_counter() - t0
    ctrl = HandoverController()
    times = {"env step": [], "sensors": [], "graph step": [], "candidates + controller": []}
    for _ in range(args.steps):
        t = time.perf_counter()
        result = graph.step(frame.measurements, frame.actions)
        times["graph step"].append(time.perf_counter() - t)
        t = time.perf_counter()
        for arm in ("giver", "receiver"):
            c = arm_candidates(result, arm)
            ctrl.displacement(c, c.steepest)
            ctrl.grip(result, arm)
        times["candidates + controller"].append(time.perf_counter() - t)
        actions = {k: v.numpy() for k, v in expert(graph, result, {}).items()}
        t = time.perf_counter()
        frame = driver.step(actions)
        times["env step"].append(driver.sim_time - sum(times["env step"]))
        times["sensors"].append(time.perf_counter() - t - times["env step"][-1])
        if driver.done:
            frame = driver.reset(1)
            expert.reset(frame)
    env.close()
    print(f"handover benchmark: {args.steps} control steps, {args.obstacles} obstacle(s); torch threads 1; "
          "shared 2-core machine")
    print(f"  build: environment {build_env:.1f} s (robosuite model + first reset), graph {build_graph_s:.2f} s")
    print(f"  {'part':<26}{'median ms':>10}{'p90 ms':>9}{'per s':>8}")
    for k, v in times.items():
        a = 1e3 * np.asarray(v)
        print(f"  {k:<26}{np.median(a):>10.2f}{np.quantile(a, 0.9):>9.2f}{1e3 / np.median(a):>8.0f}")
    total = sum(np.median(1e3 * np.asarray(v)) for v in times.values())
    print(f"  {'closed loop (sum)':<26}{total:>10.2f}{'':>9}{1e3 / total:>8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
