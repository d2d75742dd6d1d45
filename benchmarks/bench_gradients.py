"""Path gradients against central finite differences through GTSAM, on the tour graph and the task graphs.

For each graph a closed-loop AICON run is recorded (the task's smoke configuration, seed 3), then
:func:`wtfg.gradcheck.check_paths` re-runs the first K steps on GTSAM from ``reset()`` with the last
action perturbed and compares every connected goal and action. Printed per graph and estimator mode:
the worst relative error over the (goal, action) pairs, and the steps in which a smoother relinearised.

    python benchmarks/bench_gradients.py [--steps 1 5 10] [--tasks search pressure-plate handover]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def _as_smoother(graph, lag: int):
    """The same graph with every estimator a fixed-lag smoother of ``lag`` steps."""
    from wtfg.graph import AiconGraph

    s = graph.structure
    ests = {n: dataclasses.replace(e, lag=lag, reanchor_every=max(e.reanchor_every, lag))
            for n, e in s.estimators.items()}
    return AiconGraph(dataclasses.replace(s, estimators=ests))


def _task_steps(name: str):
    from wtfg.episodes import play
    from wtfg.gradcheck import recorded_steps
    from wtfg.task import get_task

    task = get_task(name)
    eps = task.episodes(task.smoke_configs())
    ep = play(eps, "aicon", 3)
    z, u = recorded_steps(ep.rollout)
    graph = eps.graph(3)
    return graph, z, u, eps


def main(argv=None) -> int:
    from wtfg.gradcheck import check_paths, replay

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, nargs="+", default=[1, 5, 10])
    p.add_argument("--tasks", nargs="+", default=["search", "pressure-plate", "handover"])
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    import test_gradcheck as T

    graphs = [("tour", T._tour_graph(), *T._tour_steps(max(args.steps)), None)]
    for name in args.tasks:
        g, z, u, eps = _task_steps(name)
        graphs.append((name, g, z, u, eps))
    print(f"{'graph':<16} {'estimators':<14} {'steps':>5} {'worst rel. error':>17} {'relinearised at':>16}")
    for name, g, z, u, eps in graphs:
        for mode, graph in (("filter", g), ("smoother lag 5", _as_smoother(g, 5))):
            for k in args.steps:
                if k > len(z):
                    continue
                rows = check_paths(graph, z[:k], u[:k], eps=1e-6)
                flagged = [n + 1 for n in range(k) if replay(graph, z[:n + 1], u[:n + 1]).relinearized]
                worst = max((r.error for r in rows), default=float("nan"))
                print(f"{name:<16} {mode:<14} {k:>5} {worst:>17.2e} {str(flagged or '-'):>16}", flush=True)
        if eps is not None:
            eps.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
