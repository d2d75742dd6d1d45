"""`wtfg run search` (and `wtfg demos search`): registered by wtfg.cli."""

from __future__ import annotations

import sys
from pathlib import Path


def _run(args) -> int:
    import torch

    from wtfg.cli import config_from_args
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.experiment import RunConfig, run_search
    from wtfg.tasks.search.graph import GraphConfig
    from wtfg.tasks.search.policies import PolicyConfig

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


def register(run, demos) -> None:
    """Add this task's sub-commands to `wtfg run` and `wtfg demos`."""
    from wtfg.cli import add_config_arguments
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.experiment import RunConfig
    from wtfg.tasks.search.graph import GraphConfig
    from wtfg.tasks.search.policies import POLICIES, PolicyConfig

    p = run.add_parser(
        "search", help="multi-robot search: a quadrotor charts, a ground robot collects (paper task 1)",
        description="Runs seeded episodes of the search task with a policy that needs no learning and writes "
        "summary.json (per-episode metrics, mean/std, options), one MCAP log per episode and episode.png.",
    )
    add_config_arguments(p, RunConfig)
    for action in p._actions:
        if action.dest == "policy":
            action.choices = sorted(POLICIES)
    add_config_arguments(p, SearchConfig)
    add_config_arguments(p, GraphConfig)
    add_config_arguments(p, PolicyConfig)
    p.add_argument("--out", default="runs/search", help="output folder (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
