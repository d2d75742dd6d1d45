"""Normalised innovations of every gated interconnection on a task's episodes, with the gate held open.

Per interconnection kind (robot indices merged): the number of readings, and the mean, median and 99th
percentile of ``ε/m = rᵀ S⁻¹ r / m`` (1 on average for a consistent estimator; the 0.999 gate of a
2-D reading lies at 6.9). Use it to tune process noise, or to see what the gate would reject.

    python benchmarks/bench_innovations.py pressure-plate ld --seeds 100 101
"""

from __future__ import annotations

import argparse
import collections
import warnings

import numpy as np
import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("task")
    p.add_argument("policy")
    p.add_argument("--seeds", type=int, nargs="+", default=[100, 101])
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    import wtfg.graph as G
    from wtfg.episodes import play
    from wtfg.task import get_task

    seen = collections.defaultdict(list)

    def admit(self, ic, r, H, P, R, probability):  # the gate, held open: record ε/m and accept
        S = H @ P @ H.T + R
        seen[ic.name].append(float(r @ torch.linalg.solve(S, r)) / ic.dim)
        return True

    G._GateLog.admit = admit
    task = get_task(args.task)
    eps = task.episodes(task.default_configs())
    for s in args.seeds:
        play(eps, args.policy, s, keep=False)
    eps.close()
    groups = collections.defaultdict(list)
    for k, v in seen.items():
        groups["_".join(w for w in k.split("_") if not w.isdigit())].extend(v)
    print(f"{'interconnection':<32} {'readings':>8} {'mean ε/m':>9} {'median':>8} {'p99':>8}")
    for k, v in sorted(groups.items()):
        v = np.array(v)
        print(f"{k:<32} {len(v):>8} {v.mean():>9.3g} {np.median(v):>8.3g} {np.quantile(v, 0.99):>8.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
