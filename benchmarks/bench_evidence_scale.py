"""Seconds for one task-scale class's Laplace evidence at d ≈ 10⁵ (issue target: < 60 s on 2 cores).

Run ``python benchmarks/bench_evidence_scale.py [--decisions FILE.npz] [--rows 430]``. Without a
file it records decisions of the search task's AICON (seeds from 2,000,000, 60-step episodes) first.
For world/task (the B.1 modulator, 176k parameters) and end-to-end[mlp] (the shipped MLP encoder on
the raw window, 129k) it prints ``d``, the rows, the seconds of the first MAP fit (L-BFGS,
``NETWORK_FIT.max_iter`` iterations), of one K-FAC curvature, and of the whole
:func:`~wtfg.evidence.laplace.fit_laplace` under :data:`~wtfg.evidence.scale.NETWORK_FIT` (16
alternations of 30-iteration re-fits and prior precisions), its log evidence, and the machine's load
average while it ran. ``--threads`` sets torch's threads (default: every core).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import torch


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--decisions", help="a decisions .npz (wtfg.evidence.decisions); default: record AICON's")
    p.add_argument("--rows", type=int, default=430, help="decisions to fit (the first ones)")
    p.add_argument("--episodes", type=int, default=8, help="episodes to record without --decisions")
    p.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=UserWarning)
    from wtfg.evidence.curvature import curvature
    from wtfg.evidence.decisions import Decisions, SteepestBehaviour, record_decisions
    from wtfg.evidence.laplace import _map, fit_laplace
    from wtfg.evidence.networks import EndToEndClass, ModulatorClass
    from wtfg.evidence.scale import NETWORK_FIT
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.modulated import SearchModulatorEnv, modulator

    if args.decisions:
        decisions = Decisions.load(args.decisions)
    else:
        env = SearchModulatorEnv(targets=(2, 3, 4, 5), env=SearchConfig(max_steps=60))
        decisions = record_decisions(env, SteepestBehaviour(), range(2_000_000, 2_000_000 + args.episodes))
    data = decisions.dataset()
    data = data.head(min(args.rows, len(data)))
    print(f"{len(data)} decisions, torch threads {torch.get_num_threads()}")
    print(f"| class | d | N | MAP ({NETWORK_FIT.max_iter} it) s | K-FAC s | fit_laplace s | log evidence | load |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for cls in (ModulatorClass(lambda: modulator(steepest_prior=None)), EndToEndClass("mlp")):
        layout = cls.layout(data)
        theta0 = cls.initial(layout, torch.Generator().manual_seed(0))
        prior, alpha = cls.prior_mean(layout), torch.ones(layout.dim, dtype=torch.float64)
        t = time.perf_counter()
        theta, _ = _map(cls, layout, data, theta0, prior, alpha, 1.0, NETWORK_FIT.max_iter)
        t_map = time.perf_counter() - t
        t = time.perf_counter()
        curvature(cls, data, theta, "kron")
        t_kron = time.perf_counter() - t
        t = time.perf_counter()
        report = fit_laplace(cls, data, NETWORK_FIT).report
        t_fit = time.perf_counter() - t
        print(f"| {cls.name} | {layout.dim} | {len(data)} | {t_map:.1f} | {t_kron:.2f} | {t_fit:.1f} | "
              f"{report.log_evidence:.1f} | {os.getloadavg()[0]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
