"""`wtfg run handover` (and `wtfg demos handover`): registered by wtfg.cli."""

from __future__ import annotations

import sys
from pathlib import Path


def _setup(args):
    import torch

    torch.set_num_threads(1)  # tiny tensors: more intra-op threads only add overhead (see DESIGN.md)
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.experiment import RunConfig

    from wtfg.cli import config_from_args

    return config_from_args(EnvConfig, args), config_from_args(RunConfig, args)


def _print_summary(prog: str, s: dict) -> None:
    print(f"{prog}: policy {s['policy']}, condition {s['condition']}, {s['obstacles']} obstacle(s), "
          f"{s['episodes']} episodes from seed {s['seed']}")
    print(f"  success rate {s['success_rate']:.2f} ({s['successes']}/{s['episodes']}), giver grasped in "
          f"{100 * s['giver_grasp_rate']:.0f} %, mean steps {s['mean_steps']:.0f}")
    print(f"  env steps/s {s['env_steps_per_s']:.0f} (robosuite alone), graph step {s['graph_step_ms_median']:.1f} ms "
          "median (GTSAM + gradient paths + policy)")
    if "demos" in s:
        d = s["demos"]
        print(f"  demos: {d['labelled_rows']} labelled arm-steps, soft-label residual median "
              f"{d['label_residual_median']:.3f}, "
              f"90th percentile {d['label_residual_p90']:.3f}; {d['file']}")
    for k, v in s["files"].items():
        if v:
            print(f"  {k}: {v[0]}{f' (+{len(v) - 1} more)' if len(v) > 1 else ''}")


def _run(args) -> int:
    from wtfg.tasks.handover.experiment import run_handover

    try:
        env, run = _setup(args)
        s = run_handover(args.policy, env, run, Path(args.out), progress=not args.quiet)
    except ValueError as err:
        print(f"wtfg run handover: {err}", file=sys.stderr)
        return 2
    _print_summary("wtfg run handover", s)
    print(f"  summary: {Path(args.out) / 'summary.json'}")
    return 0


def _demos(args) -> int:
    from wtfg.tasks.handover.experiment import record_demos

    try:
        env, run = _setup(args)
        s = record_demos(env, run, Path(args.out), progress=not args.quiet)
    except ValueError as err:
        print(f"wtfg demos handover: {err}", file=sys.stderr)
        return 2
    _print_summary("wtfg demos handover", s)
    return 0


def register(run, demos) -> None:
    """Add this task's sub-commands to `wtfg run` and `wtfg demos`."""
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.experiment import POLICIES, RunConfig

    from wtfg.cli import add_config_arguments

    p = run.add_parser(
        "handover", help="bimanual handover over box obstacles (two Pandas, robosuite)",
        description="Two opposed Franka Pandas hand an object over a box obstacle. Runs seeded episodes of "
        "steepest-path AICON or the scripted expert through the handover AICON graph; writes summary.json, "
        "one MCAP log per episode and path plots (and snapshots with --render-offscreen).",
    )
    p.add_argument("--policy", choices=POLICIES, default="aicon", help="policy (default: %(default)s)")
    add_config_arguments(p, EnvConfig)
    add_config_arguments(p, RunConfig)
    p.add_argument("--out", default="runs/handover", help="output folder (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)

    d = demos.add_parser(
        "handover", help="scripted-expert handover demonstrations with NNLS soft labels",
        description="Runs the scripted expert and records, per step and arm, the seven candidate directions, "
        "their validity mask and the soft label of the demonstrated direction (demos.npz), with summary.json, "
        "MCAP logs and path plots.",
    )
    add_config_arguments(d, EnvConfig)
    add_config_arguments(d, RunConfig)
    d.add_argument("--out", default="runs/handover_demos", help="output folder (default: %(default)s)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=_demos)
