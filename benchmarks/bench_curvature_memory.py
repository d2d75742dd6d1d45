"""Seconds and peak memory of one K-FAC curvature of each end-to-end encoder on recorded decisions.

Run ``python benchmarks/bench_curvature_memory.py --decisions FILE.npz [--rows 568] [--encoders mlp lstm
transformer] [--backward-budget N]``. The decisions come from ``results/development/evidence_scale/run.py``
(``<task>/decisions/<kind>.npz``; a handover file is read as :class:`~wtfg.tasks.handover.evidence.HandoverDecisions`).
Each encoder runs in a fresh process, so the peak resident memory printed is its own. ``--backward-budget``
sets :data:`wtfg.evidence.curvature.BACKWARD_BUDGET`, the numbers one chunk's batched backward may hold; a
huge value (``1e18``) gives the chunking before that bound existed (rows limited by the Jacobians' size only).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import warnings


def one(args) -> dict:
    import torch
    import wtfg.evidence.curvature as curv
    from wtfg.evidence.decisions import Decisions
    from wtfg.evidence.networks import EndToEndClass

    warnings.filterwarnings("ignore", category=UserWarning)
    torch.set_num_threads(args.threads)
    if args.backward_budget is not None:
        curv.BACKWARD_BUDGET = int(args.backward_budget)
    loader = Decisions
    if "handover" in args.decisions:
        from wtfg.tasks.handover.evidence import HandoverDecisions as loader
    data = loader.load(args.decisions).dataset()
    data = data.head(min(args.rows, len(data)))
    cls = EndToEndClass(args.one)
    layout = cls.layout(data)
    theta = cls.prior_mean(layout)
    per_row = curv._activations_per_row(cls, data, theta)
    t = time.perf_counter()
    curv.curvature(cls, data, theta, "kron")
    return {"encoder": args.one, "d": layout.dim, "rows": len(data), "seconds": time.perf_counter() - t,
            "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, "saved_per_row": per_row,
            "budget": curv.BACKWARD_BUDGET}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--decisions", required=True, help="a decisions .npz of the evidence study")
    p.add_argument("--rows", type=int, default=568, help="decisions to use (the first ones)")
    p.add_argument("--encoders", nargs="+", default=["mlp", "lstm", "transformer"])
    p.add_argument("--backward-budget", type=float, help="BACKWARD_BUDGET for this run (default: the library's)")
    p.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads")
    p.add_argument("--one", help=argparse.SUPPRESS)  # the child process: one encoder, its figures as JSON
    args = p.parse_args()
    if args.one:
        print(json.dumps(one(args)))
        return
    print(f"load average {os.getloadavg()[0]:.2f}")
    print("| encoder | d | rows | saved numbers per row | backward budget | K-FAC curvature s | peak memory GB |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for kind in args.encoders:
        cmd = [sys.executable, __file__, "--decisions", args.decisions, "--rows", str(args.rows), "--one", kind,
               "--threads", str(args.threads)]
        if args.backward_budget is not None:
            cmd += ["--backward-budget", str(args.backward_budget)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        r = json.loads(out)
        print(f"| {r['encoder']} | {r['d']:,} | {r['rows']} | {r['saved_per_row']:,} | {r['budget']:.0e} | "
              f"{r['seconds']:.1f} | {r['peak_gb']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
