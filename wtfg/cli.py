"""The ``wtfg`` command line. A thin face: each command imports what it needs when it runs."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


def add_config_arguments(parser: argparse.ArgumentParser, config_cls, choices: dict | None = None) -> None:
    """One ``--option`` per field of a config dataclass, with its default and help.

    ``choices`` maps a field name to the values its option accepts.
    """
    choices = choices or {}
    for f in dataclasses.fields(config_cls):
        flag = "--" + f.name.replace("_", "-")
        help_ = f.metadata.get("help", "")
        if f.type in (bool, "bool"):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=help_)
        else:
            type_name = f.type if isinstance(f.type, str) else f.type.__name__
            kind = {"int": int, "float": float, "str": str}.get(type_name, str)
            parser.add_argument(flag, type=kind, default=f.default, choices=choices.get(f.name),
                                help=f"{help_} (default: %(default)s)")


def config_from_args(config_cls, args: argparse.Namespace):
    return config_cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(config_cls)})


def _demo(args) -> int:
    from wtfg.demo import DemoConfig, run_demo

    config = config_from_args(DemoConfig, args)
    s = run_demo(config, Path(args.out), progress=not args.quiet)
    reached = f"reached at step {s.reached_at}" if s.reached_at is not None else "NOT reached"
    print(f"wtfg demo: point robot → target, {s.steps} steps at {1 / config.dt:.0f} Hz, target {reached}")
    print(f"  final distance robot–target (true): {s.final_distance:.4f} m")
    print(f"  final error of the target estimate:  {s.target_error:.4f} m")
    print(f"  final error of the robot estimate:   {s.robot_error:.4f} m")
    print(f"  control steps/s (median step, GTSAM + gradient paths + rule): {s.steps_per_second:.0f}")
    print(f"  log:  {s.log}  (MCAP, opens in Foxglove; `wtfg replay {s.log}` re-runs its estimation)")
    print(f"  plot: {s.plot}")
    return 0 if s.reached_at is not None else 1


def _replay(args) -> int:
    from wtfg.replay import replay_log

    r = replay_log(args.log, progress=not args.quiet)
    print(f"wtfg replay: {r.log}, {r.steps} steps re-estimated from the logged sensors and actions")
    width = max(map(len, r.mean_diff), default=9)
    print(f"  {'estimator':<{width}}  max |Δ mean|   max |Δ cov|")
    for n in r.mean_diff:
        print(f"  {n:<{width}}  {r.mean_diff[n]:.3e}     {r.cov_diff[n]:.3e}")
    ok = r.max_mean_diff <= args.tolerance and r.max_cov_diff <= args.tolerance
    print(f"  {'identical' if ok else 'DIFFERENT'} within tolerance {args.tolerance:g}")
    return 0 if ok else 1


def _estimate_search(args) -> int:
    from wtfg.tasks.search.consistency import estimate_search

    assumed = [None if a == "matched" else float(a) for a in args.assumed]
    try:
        s = estimate_search(args.data, args.out, noise_scales=args.noise_scales, dropouts=args.dropouts,
                            assumed_scales=assumed, by=args.by, discovered_only=args.discovered_only, seed=args.seed,
                            progress=not args.quiet)
    except (FileNotFoundError, ValueError) as err:
        print(f"wtfg estimate search: {err}", file=sys.stderr)
        return 2
    rows = s["rows"]
    print(f"wtfg estimate search: {len(rows)} rows from the runs in {args.data}")
    keys = [k for k in ("group", "estimator", "noise_scale", "dropout", "assumed_scale", "rmse", "nees_mean",
                        "nis_mean") if k in rows[0]]
    print("  " + "  ".join(f"{k:>13}" for k in keys))
    for r in rows:
        print("  " + "  ".join(f"{r[k]:>13.4g}" if isinstance(r[k], float) else f"{str(r[k]):>13}" for k in keys))
    print(f"  {args.out}/consistency.json|csv|png")
    return 0


def _estimate_plaza(args) -> int:
    from wtfg.tasks.plaza.experiment import RunConfig, run_plaza
    from wtfg.tasks.plaza.graphs import PlazaConfig

    try:
        s = run_plaza(args.dataset, args.graph, bias=args.bias, out=Path(args.out),
                      config=config_from_args(PlazaConfig, args), run=config_from_args(RunConfig, args),
                      progress=not args.quiet)
    except (FileNotFoundError, ValueError) as err:
        print(f"wtfg estimate plaza: {err}", file=sys.stderr)
        return 2
    r = s["rmse"]
    print(f"wtfg estimate plaza: {s['dataset']}, graph {s['graph']}{' + bias estimator' if s['bias'] else ''}, "
          f"{s['seconds_of_data']:.0f} s of data, {s['odometry']} odometry readings + {s['ranges']} ranges")
    print("  position RMSE vs ground truth [m]:")
    print(f"    recursive estimate     {r['recursive']:8.3f}")
    print(f"    dead reckoning (model) {r['dead_reckoning']:8.3f}    dataset's own DRp {r['dataset_DRp']:8.3f}")
    if "batch" in r:
        ratio = s["rmse_ratio_recursive_over_batch"]
        print(f"    GTSAM batch (bound)    {r['batch']:8.3f}    recursive / batch {ratio:.2f}")
    n = s["nees"]
    print(f"  position NEES: mean {n['mean']:.2f} (2 if consistent), {100 * n['fraction_inside_95']:.1f} % inside "
          f"the 95 % chi-square bounds [{n['bounds_95'][0]:.3f}, {n['bounds_95'][1]:.2f}]")
    if "bias_estimate" in s:
        print(f"  range bias estimate: {s['bias_estimate']:.3f} m")
    if "beacon_error" in s:
        print("  beacon errors [m]: " + ", ".join(f"{k}: {v:.2f}" for k, v in s["beacon_error"].items()))
    print(f"  run time {s['run_time_s']:.1f} s; {s['frames_per_s']:.0f} frames/s, "
          f"{s['measurements_per_s']:.0f} measurements/s ({s['estimators']} estimators)")
    for k, v in s.get("outputs", {}).items():
        print(f"  {k}: {v}")
    return 0


# Task packages that add `wtfg run TASK` and `wtfg demos TASK`: each module has
# register(run, demos), where run and demos are argparse sub-parser collections.
TASK_COMMANDS = ("wtfg.tasks.search.cli", "wtfg.tasks.handover.cli", "wtfg.tasks.pressure_plate.cli")


def _eval(args) -> int:
    from wtfg.evaluation import evaluate, select_sweeps, task_evaluation

    task = task_evaluation(args.task)
    seeds, episodes, values = args.seeds, args.episodes, None
    if args.quick:
        seeds, episodes, values = task.quick["seeds"], task.quick["episodes"], task.quick["values"]
    methods = args.methods.split(",") if args.methods else None
    sweep_methods = args.sweep_methods.split(",") if args.sweep_methods else None
    try:
        if args.no_sweeps and (args.sweep or args.sweeps_only):
            raise ValueError("--no-sweeps leaves out every sweep; drop it to run --sweep/--sweeps-only")
        only = select_sweeps(task, args.sweep) if args.sweep else None
        rows = evaluate(task, methods, seeds=seeds, episodes=episodes, out=Path(args.out), sweeps=not args.no_sweeps,
                        values=values, sweep_methods=sweep_methods, sweep_episodes=args.sweep_episodes,
                        backend=args.backend, workers=args.workers, progress=not args.quiet, only_sweeps=only,
                        grid=not args.sweeps_only)
    except (ValueError, RuntimeError) as err:
        print(f"wtfg eval: {err}", file=sys.stderr)
        return 2
    import json

    summary = json.loads((Path(args.out) / "summary.json").read_text())
    m = summary["metric"]
    print(f"wtfg eval {task.name}: {len(rows)} episodes ({seeds} seeds × {episodes} episodes per method and "
          f"condition) in {args.out}")
    for r in summary["rows"]:
        if r["condition"] == "in_distribution" or args.sweeps_only:
            where = "" if r["condition"] == "in_distribution" else f" {r['condition']}={r['value']}"
            print(f"  {r['method']:<16}{where} {m} {r[m + '_mean']:.3f} ± {r[m + '_ci95']:.3f} (95 % CI over seeds)")
    print(f"  tables: {args.out}/results.csv (one row per episode), {args.out}/summary.csv; "
          f"figures: wtfg figures {args.out}")
    return 0


def _train(args) -> int:
    import torch

    from wtfg.learning import train_task

    torch.set_num_threads(args.threads)
    out = Path(args.out or f"runs/train/{args.task}/{args.method}/seed{args.seed}")
    try:
        r = train_task(args.task, args.method, seed=args.seed, out=out, iterations=args.iterations,
                       frames_per_batch=args.frames_per_batch, progress=not args.quiet, init=args.init,
                       critic_warmup=args.critic_warmup, policy_lr=args.policy_lr, workers=args.workers)
    except (ValueError, FileNotFoundError) as err:
        print(f"wtfg train: {err}", file=sys.stderr)
        return 2
    head = f"wtfg train {r['task']} --method {r['method']} --seed {r['seed']}:"
    if "iterations" in r:
        print(f"{head} {r['iterations']} PPO iterations, {r['frames']} environment steps, {r['wall_s']:.1f} s")
        print(f"  mean episode return in the last iteration: {r['final_mean_return']:.2f}")
        print(f"  {out}/model.pt (policy), curve.csv / curve.png, checkpoint.pt (rerun the command to resume)")
    else:
        extra = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items()
                          if k not in ("task", "method", "seed", "wall_s"))
        print(f"{head} {r['wall_s']:.1f} s; {extra}")
        print(f"  {out}/model.pt (policy), training.json")
    return 0


def _evidence(args) -> int:
    import torch

    from wtfg.evidence.tasks import task_evidence

    torch.set_num_threads(1)
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else None
    try:
        r = task_evidence(args.task, args.data, args.out, sizes=sizes, max_rows=args.max_rows)
    except (FileNotFoundError, ValueError) as err:
        print(f"wtfg evidence: {err}", file=sys.stderr)
        return 2
    print(f"wtfg evidence {args.task}: {r['rows']} decisions from {args.data}")
    for rep in r["table"].reports:
        print(f"  {rep.name:<18} log evidence {rep.log_evidence:10.2f}   fit {rep.log_likelihood:10.2f}   d = {rep.d}")
    print(f"  ranking: {' > '.join(r['ranking'])}")
    print(f"  {args.out}/evidence.json|md (table, eq. evidence_ratio terms), evidence_curve.json|md|png (vs N)")
    return 0


def _figures(args) -> int:
    from wtfg.figures import draw_figures

    try:
        made = draw_figures(args.dir, args.out)
    except (FileNotFoundError, ValueError) as err:
        print(f"wtfg figures: {err}", file=sys.stderr)
        return 2
    print(f"wtfg figures: {len(made['figures'])} files; results page {made['page']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from wtfg import __version__

    parser = argparse.ArgumentParser(
        prog="wtfg",
        description="wtfg: world/task factorization for robot learning. The world factor is an AICON graph "
        "(recursive estimators on GTSAM joined by active interconnections); the task factor modulates "
        "its gradient paths.",
    )
    parser.add_argument("--version", action="version", version=f"wtfg {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    from wtfg.demo import DemoConfig

    demo = sub.add_parser(
        "demo", help="run a small self-contained AICON graph (point robot reaches a target)",
        description="A 2-D point robot with a noisy position sensor reaches a target it sees through a noisy "
        "range-bearing sensor, driven by AICON's steepest gradient path. Writes an MCAP log and a PNG plot.",
    )
    add_config_arguments(demo, DemoConfig)
    demo.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_demo)

    replay = sub.add_parser(
        "replay", help="re-run estimation from a run log and report the difference to the logged beliefs",
        description="Feeds the sensor and action topics of an MCAP run log back into the graph the log names "
        "and compares the re-estimated beliefs with the logged ones.",
    )
    replay.add_argument("log", help="an MCAP run log written by wtfg")
    replay.add_argument("--tolerance", type=float, default=1e-9,
                        help="largest accepted difference (default: %(default)s)")
    replay.add_argument("--quiet", action="store_true", help="no progress bar")
    replay.set_defaults(func=_replay)

    from wtfg.tasks.plaza.experiment import RunConfig
    from wtfg.tasks.plaza.graphs import GRAPHS, PlazaConfig

    estimate = sub.add_parser(
        "estimate", help="recursive estimation on recorded data (the Plaza range-only datasets, recorded task runs)",
        description="Runs the recursive estimators of an AICON graph over recorded data and checks them against "
        "ground truth: on Plaza with dead reckoning and GTSAM batch smoothing of the same factors, on recorded "
        "search runs with NEES and NIS against their chi-square bounds.",
    )
    family = estimate.add_subparsers(dest="family", metavar="DATASET", required=True)
    srch = family.add_parser(
        "search", help="the search graph's position estimators on recorded `wtfg run search` runs: NEES, NIS",
        description="Re-runs the search graph's estimators on the MCAP logs of `wtfg run search --out DIR` with the "
        "sensor noise scaled and readings dropped (seeded), and reports RMSE, median error, NEES and NIS against "
        "their chi-square bounds. 'assumed' is the noise the graph assumes: matched (the scaled one) or a fixed "
        "scale (1: the graph keeps its nominal noise). Writes consistency.json, .csv and .png to --out.",
    )
    srch.add_argument("--data", required=True, help="the --out folder of `wtfg run search` (its MCAP logs)")
    srch.add_argument("--noise-scales", type=float, nargs="+", default=[1.0, 2.0, 4.0],
                      help="sensor noise scales (default: %(default)s)")
    srch.add_argument("--dropouts", type=float, nargs="+", default=[0.0, 0.5, 0.8],
                      help="probabilities of dropping a reading (default: %(default)s)")
    srch.add_argument("--assumed", nargs="+", default=["matched", "1"],
                      help="noise the graph assumes: matched or a scale (default: %(default)s)")
    srch.add_argument("--by", choices=("estimator", "group"), default="group",
                      help="one row per estimator or per group of estimators (default: %(default)s)")
    srch.add_argument("--discovered-only", action="store_true", help="judge targets only once sighted")
    srch.add_argument("--seed", type=int, default=0, help="seed of the dropout (default: %(default)s)")
    srch.add_argument("--out", default="runs/search_consistency", help="output folder (default: %(default)s)")
    srch.add_argument("--quiet", action="store_true", help="no progress bar")
    srch.set_defaults(func=_estimate_search)
    plaza = family.add_parser(
        "plaza", help="the CMU Plaza range-only datasets shipped in the gtsam wheel",
        description="Odometry and ultra-wideband ranges to four beacons of a real wheeled robot. Writes "
        "summary.json, beliefs.mcap (Foxglove) and plaza.png to --out.",
    )
    plaza.add_argument("--dataset", default="Plaza1",
                       help="Plaza1, Plaza2 or a path to a Plaza .mat file (default: %(default)s)")
    plaza.add_argument("--graph", choices=GRAPHS, default="localisation",
                       help="localisation (known beacons) or slam (beacons estimated) (default: %(default)s)")
    plaza.add_argument("--bias", action="store_true", help="estimate the range bias with its own estimator")
    add_config_arguments(plaza, PlazaConfig)
    add_config_arguments(plaza, RunConfig)
    plaza.add_argument("--out", default="runs/plaza", help="output folder (default: %(default)s)")
    plaza.add_argument("--quiet", action="store_true", help="no progress bar")
    plaza.set_defaults(func=_estimate_plaza)

    run = sub.add_parser(
        "run", help="run episodes of a task with a policy; writes summary.json, MCAP logs and a PNG",
        description="Runs seeded episodes of one of the paper's tasks with a policy that needs no learning "
        "(AICON's steepest path, analytical baselines, experts) and writes the metrics, logs and a figure.",
    )
    run_tasks = run.add_subparsers(dest="task", metavar="TASK", required=True)
    demos = sub.add_parser(
        "demos", help="record expert demonstrations of a task (for learning from demonstrations)",
        description="Runs a task's scripted expert and records its demonstrations with their labels.",
    )
    demos_tasks = demos.add_subparsers(dest="task", metavar="TASK", required=True)
    from wtfg.evaluation import TASKS

    ev = sub.add_parser(
        "eval", help="the evaluation protocol: every method on the same seeded episodes, with sweeps",
        description="Runs methods × seeds × episodes, in distribution and over the task's generalisation and "
        "out-of-distribution sweeps, in a process pool (or on Ray). Writes results.csv (one row per episode), "
        "summary.csv/json (mean and 95 % CI over seeds); an interrupted run resumes where it stopped.",
    )
    ev.add_argument("task", choices=sorted(TASKS), help="the task")
    ev.add_argument("--methods", default="", help="comma-separated methods (default: all of the task's)")
    ev.add_argument("--seeds", type=int, default=5, help="seeds (default: %(default)s)")
    ev.add_argument("--episodes", type=int, default=100, help="episodes per seed (default: %(default)s)")
    ev.add_argument("--sweep-methods", default="", help="comma-separated methods of the sweeps (default: --methods)")
    ev.add_argument("--sweep-episodes", type=int, default=None,
                    help="episodes per seed in each sweep condition (default: --episodes)")
    ev.add_argument("--quick", action="store_true", help="a few seeds, episodes and sweep values: minutes")
    ev.add_argument("--no-sweeps", action="store_true", help="in distribution only")
    ev.add_argument("--sweep", action="append", default=[], metavar="CONDITION[=V1,V2]",
                    help="run only this sweep, or only these of its values (repeatable; e.g. --sweep ood=wrench "
                    "--sweep obstacles); default: every sweep")
    ev.add_argument("--sweeps-only", action="store_true",
                    help="leave out the in-distribution grid (run the sweeps alone)")
    ev.add_argument("--backend", choices=("process", "serial", "ray"), default="process",
                    help="process pool (default), serial, or a Ray cluster (pip install -e '.[cluster]')")
    ev.add_argument("--workers", type=int, default=None, help="parallel episodes (default: all cores)")
    ev.add_argument("--out", default="runs/eval", help="output folder (default: %(default)s)")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=_eval)

    from wtfg.learning import METHODS, TRAINABLE

    tr = sub.add_parser(
        "train", help="train the task factor (rl, ld) or an end-to-end baseline (mlp, rnn, mamba, transformer)",
        description="PPO with per-robot advantages on the gradient-path modulator (rl), the same with the expert "
        "bonus or the task's demonstration learner (ld), or direct-action PPO baselines. Writes curve.csv/png, a "
        "resumable checkpoint.pt and model.pt; run the same command again to resume an interrupted run.",
    )
    tr.add_argument("task", choices=sorted(TRAINABLE), help="the task")
    tr.add_argument("--method", choices=METHODS, default="rl", help="what to train (default: %(default)s)")
    tr.add_argument("--seed", type=int, default=0, help="seed (default: %(default)s)")
    tr.add_argument("--iterations", type=int, default=None, help="PPO iterations (default: the task's budget)")
    tr.add_argument("--frames-per-batch", type=int, default=None,
                    help="environment steps per PPO iteration (default: the task's)")
    tr.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s; small models "
                    "run fastest on one)")
    tr.add_argument("--out", default=None, help="output folder (default: runs/train/TASK/METHOD/seedS)")
    tr.add_argument("--init", default=None, metavar="MODEL",
                    help="start rl from this trained task-factor model.pt instead of fresh weights (e.g. the "
                    "task's LD model: RL fine-tuning from demonstrations; the paper's RL starts fresh). The "
                    "handover's joint selector is first fitted to the LD selector's decisions")
    tr.add_argument("--critic-warmup", type=int, default=None, metavar="N",
                    help="first N PPO iterations fit only the critic (useful with --init; default: 0)")
    tr.add_argument("--policy-lr", type=float, default=None, metavar="LR",
                    help="the PPO actor's learning rate (default: the task's, 3e-4; smaller keeps an --init "
                    "model closer to where it started)")
    tr.add_argument("--workers", type=int, default=None, metavar="N",
                    help="episode processes of the handover's rl trainer (default: every core; the other "
                    "trainers play in one process)")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)

    from wtfg.evidence.tasks import READERS

    evd = sub.add_parser(
        "evidence", help="Laplace model evidence of structure-only, world/task and end-to-end classes on task data",
        description="Reads a task's recorded demonstrations (e.g. `wtfg demos search --out DIR`), fits every policy "
        "class (MAP + Laplace, evidence-optimal priors) and writes the evidence table with the eq. evidence_ratio "
        "decomposition (JSON + Markdown) and the evidence against dataset size (JSON, Markdown, PNG).",
    )
    evd.add_argument("task", choices=sorted(READERS), help="the task whose recordings --data holds")
    evd.add_argument("--data", required=True, help="the folder a task's `wtfg demos` command wrote")
    evd.add_argument("--out", default="runs/evidence", help="output folder (default: %(default)s)")
    evd.add_argument("--sizes", default="", help="comma-separated dataset sizes for the curve (default: 10,30,100,...)")
    evd.add_argument("--max-rows", type=int, default=None, help="use only the first this many decisions")
    evd.set_defaults(func=_evidence)

    fig = sub.add_parser(
        "figures", help="draw the result panels (performance, training, generalisation, OOD) and a results page",
        description="Reads the tables `wtfg eval` wrote (and any training curve.csv) under DIR; writes PNG and PDF "
        "panels and results.md.",
    )
    fig.add_argument("dir", help="a folder written by `wtfg eval` (or a parent of several)")
    fig.add_argument("--out", default=None, help="where to write (default: DIR/figures)")
    fig.set_defaults(func=_figures)

    import importlib

    for module in TASK_COMMANDS:
        importlib.import_module(module).register(run_tasks, demos_tasks)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
