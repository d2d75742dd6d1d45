"""`wtfg run search` (and `wtfg demos search`): registered by wtfg.cli."""

from __future__ import annotations

import sys
from pathlib import Path


def _run(args) -> int:
    import torch
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.experiment import RunConfig, run_search
    from wtfg.tasks.search.graph import GraphConfig
    from wtfg.tasks.search.policies import PolicyConfig

    from wtfg.cli import config_from_args

    torch.set_num_threads(1)  # small per-step tensors: extra threads only contend (DESIGN.md)
    try:
        s = run_search(config_from_args(RunConfig, args), config_from_args(SearchConfig, args),
                       config_from_args(GraphConfig, args), config_from_args(PolicyConfig, args), Path(args.out),
                       progress=not args.quiet)
    except ValueError as err:
        print(f"wtfg run search: {err}", file=sys.stderr)
        return 2
    a, env = s["aggregate"], s["options"]["env"]
    print(f"wtfg run search: policy {s['policy']}, {a['episodes']} episodes, {env['targets']} targets, "
          f"{env['obstacles']} obstacles, seed {s['options']['run']['seed']}")
    print(f"  task efficiency {a['efficiency']['mean']:.3f} ± {a['efficiency']['std']:.3f}   "
          f"all found in {100 * a['all_found_rate']:.0f} % of episodes")
    print(f"  targets found {a['found']['mean']:.2f}   episode length {a['steps']['mean']:.1f} steps   "
          f"return {a['episode_return']['mean']:.1f}")
    print(f"  {s['env_steps_per_s']:.0f} env steps/s, median graph+policy step {s['graph_step_ms_median']:.1f} ms")
    print(f"  summary: {Path(args.out) / 'summary.json'}")
    if "plot" in s.get("outputs", {}):
        print(f"  plot:    {s['outputs']['plot']}")
    return 0


def _demos(args) -> int:
    import numpy as np
    import torch
    from wtfg.tasks.search.demos import record_demos
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.graph import GraphConfig
    from wtfg.tasks.search.policies import PolicyConfig

    from wtfg.cli import config_from_args

    torch.set_num_threads(1)
    try:
        a = record_demos(args.episodes, args.seed, config_from_args(SearchConfig, args),
                         config_from_args(GraphConfig, args), config_from_args(PolicyConfig, args), Path(args.out),
                         progress=not args.quiet)
    except ValueError as err:
        print(f"wtfg demos search: {err}", file=sys.stderr)
        return 2
    labelled = int((a["ground_label"] >= 0).sum())
    print(f"wtfg demos search: {args.episodes} TSP-expert episodes, {len(a['step'])} steps, "
          f"{labelled} with a ground-robot label ({len(np.unique(a['ground_label'][a['ground_label'] >= 0]))} "
          "distinct targets)")
    print(f"  demos: {Path(args.out) / 'demos.npz'}  (fields in demos.json)")
    return 0


def register(run, demos) -> None:
    """Add this task's sub-commands to `wtfg run` and `wtfg demos`."""
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.experiment import RunConfig
    from wtfg.tasks.search.graph import GraphConfig
    from wtfg.tasks.search.policies import LEARNED, POLICIES, PolicyConfig

    from wtfg.cli import add_config_arguments

    p = run.add_parser(
        "search", help="multi-robot search: a quadrotor charts, a ground robot collects (paper task 1)",
        description="Runs seeded episodes of the search task with an analytical policy or a trained task factor "
        "(rl, ld: the shipped models, or --checkpoint) and writes "
        "summary.json (per-episode metrics, mean/std, options), one MCAP log per episode and episode.png.",
    )
    add_config_arguments(p, RunConfig, choices={"policy": sorted(POLICIES) + list(LEARNED)})
    add_config_arguments(p, SearchConfig)
    add_config_arguments(p, GraphConfig)
    add_config_arguments(p, PolicyConfig)
    p.add_argument("--out", default="runs/search", help="output folder (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)

    d = demos.add_parser(
        "search", help="the TSP expert's labelled demonstrations of the search task",
        description="Runs the TSP planner (brute-force TSP over the discovered targets) and records, per step "
        "and robot, the goal and gradient path it follows with the selector's features: demos.npz, demos.json.",
    )
    d.add_argument("--episodes", type=int, default=10, help="episodes (default: %(default)s)")
    d.add_argument("--seed", type=int, default=0, help="seed of the first episode (default: %(default)s)")
    add_config_arguments(d, SearchConfig)
    add_config_arguments(d, GraphConfig)
    add_config_arguments(d, PolicyConfig)
    d.add_argument("--out", default="runs/search_demos", help="output folder (default: %(default)s)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=_demos)
