"""`wtfg run pressure-plate` (and `wtfg demos pressure-plate`): registered by wtfg.cli."""

from __future__ import annotations

import sys
from pathlib import Path


def _run(args) -> int:
    import torch
    from wtfg.tasks.pressure_plate.env import PressurePlateConfig
    from wtfg.tasks.pressure_plate.experiment import RunConfig, run_pressure_plate
    from wtfg.tasks.pressure_plate.graph import GraphConfig
    from wtfg.tasks.pressure_plate.policies import PolicyConfig

    from wtfg.cli import config_from_args

    torch.set_num_threads(1)  # small per-step tensors: extra threads only contend (DESIGN.md)
    try:
        s = run_pressure_plate(config_from_args(RunConfig, args), config_from_args(PressurePlateConfig, args),
                               config_from_args(GraphConfig, args), config_from_args(PolicyConfig, args),
                               Path(args.out), progress=not args.quiet)
    except ValueError as err:
        print(f"wtfg run pressure-plate: {err}", file=sys.stderr)
        return 2
    a, env = s["aggregate"], s["options"]["env"]
    print(f"wtfg run pressure-plate: policy {s['policy']}, {a['episodes']} episodes, {env['robots']} ground robots, "
          f"{env['obstacles']} obstacles, seed {s['options']['run']['seed']}")
    print(f"  mean stage fraction {a['stage_fraction']['mean']:.3f} ± {a['stage_fraction']['std']:.3f}   "
          f"success in {100 * a['success_rate']:.0f} % of episodes   stages reached (0/1/2/3) {a['stage_counts']}")
    print(f"  episode length {a['steps']['mean']:.1f} steps   return {a['episode_return']['mean']:.1f}")
    print(f"  {s['env_steps_per_s']:.1f} env steps/s, median graph+policy step {s['graph_step_ms_median']:.1f} ms")
    print(f"  summary: {Path(args.out) / 'summary.json'}")
    if "plot" in s.get("outputs", {}):
        print(f"  plot:    {s['outputs']['plot']}")
    return 0


def _demos(args) -> int:
    import torch
    from wtfg.tasks.pressure_plate.demos import record_demos
    from wtfg.tasks.pressure_plate.env import PressurePlateConfig
    from wtfg.tasks.pressure_plate.graph import GraphConfig
    from wtfg.tasks.pressure_plate.policies import PolicyConfig

    from wtfg.cli import config_from_args

    torch.set_num_threads(1)
    out = Path(args.out)
    try:
        arrays = record_demos(args.episodes, args.seed, config_from_args(PressurePlateConfig, args),
                              config_from_args(GraphConfig, args), config_from_args(PolicyConfig, args), out,
                              progress=not args.quiet)
    except ValueError as err:
        print(f"wtfg demos pressure-plate: {err}", file=sys.stderr)
        return 2
    import numpy as np

    counts = np.bincount(arrays["label"], minlength=4)
    print(f"wtfg demos pressure-plate: {args.episodes} expert episodes, {len(arrays['label'])} labelled robot-steps "
          f"(plate_left {counts[0]}, plate_right {counts[1]}, door {counts[2]}, goal {counts[3]})")
    print(f"  demos: {out / 'demos.npz'}  (fields: {out / 'demos.json'})")
    return 0


def register(run, demos) -> None:
    """Add this task's sub-commands to `wtfg run` and `wtfg demos`."""
    from wtfg.tasks.pressure_plate.env import PressurePlateConfig
    from wtfg.tasks.pressure_plate.experiment import RunConfig
    from wtfg.tasks.pressure_plate.graph import GraphConfig
    from wtfg.tasks.pressure_plate.policies import LEARNED, POLICIES, PolicyConfig

    from wtfg.cli import add_config_arguments

    p = run.add_parser(
        "pressure-plate", help="pressure-plate puzzle: ground robots hold plates to open a door (paper task 3)",
        description="Runs seeded episodes of the pressure-plate task with AICON (steepest path), the E.3 expert or "
        "the KNN baseline and writes summary.json (per-episode stage fraction, success, length; mean/std; "
        "options), one MCAP log per episode and episode.png (time-coloured trajectories).",
    )
    add_config_arguments(p, RunConfig, choices={"policy": sorted(POLICIES) + list(LEARNED)})
    add_config_arguments(p, PressurePlateConfig)
    add_config_arguments(p, GraphConfig)
    add_config_arguments(p, PolicyConfig)
    p.add_argument("--out", default="runs/pressure_plate", help="output folder (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)

    d = demos.add_parser(
        "pressure-plate", help="the E.3 expert's labelled demonstrations of the pressure-plate task",
        description="Runs the expert policy and records, per step and ground robot, the target and gradient path "
        "the E.3 rules assign with the KNN features and the gradient features: demos.npz, demos.json.",
    )
    d.add_argument("--episodes", type=int, default=10, help="episodes (default: %(default)s)")
    d.add_argument("--seed", type=int, default=10**6, help="seed of the first episode (default: %(default)s)")
    add_config_arguments(d, PressurePlateConfig)
    add_config_arguments(d, GraphConfig)
    add_config_arguments(d, PolicyConfig)
    d.add_argument("--out", default="runs/pressure_plate_demos", help="output folder (default: %(default)s)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=_demos)
