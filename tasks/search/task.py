"""Task 1, heterogeneous multi-robot search, as a :class:`wtfg.task.Task` (paper section 4, appendix C).

Policies: the analytical ones (:data:`wtfg.tasks.search.policies.POLICIES`: ``aicon``, ``max-grad``,
``tsp-planner``, and the privileged ``tsp-optimum`` and ``seen-oracle``) and the shipped task
factors ``rl`` and ``ld``; the end-to-end baselines whose model is shipped. Main metric:
``efficiency``. Sweeps (paper fig. 3d-e): the number of targets (generalisation; the shipped task
factors were trained on 2-5, the paper's on 2-6) and the number of static obstacles (out of
distribution). ``wtfg estimate search`` checks the estimators' consistency on recorded runs.
"""

from __future__ import annotations

from pathlib import Path

from wtfg.tasks.search.config import GraphConfig, PolicyConfig, SearchConfig

from wtfg.task import Demonstrations, Estimation, Sweep, Task, lazy

POLICIES = ("aicon", "max-grad", "tsp-planner", "tsp-optimum", "seen-oracle", "rl", "ld")
END_TO_END = ("mlp", "rnn", "mamba", "transformer")
DEMO_FIELDS = {
    "episode": "episode index",
    "step": "step within the episode",
    "ground_label": "index of the target goal the expert assigns the ground robot (-1: none available)",
    "ground_path": "index of its steepest path among result.paths.for_action(ground action) (-1: none)",
    "drone_path": "index of the map goal's steepest path among the drone action's paths",
    "gradients": "(M, 2) ∇_a g_k of each target goal into the ground robot's action (0 where unavailable)",
    "available": "(M,) whether each target goal is available",
    "ground": "(2,) ground robot position estimate",
    "drone": "(2,) quadrotor position estimate",
    "occupancy": "(G²,) occupancy map estimate (means)",
    "sensor_noise": "the quadrotor's sensor noise std",
}
"""What ``wtfg demos search`` records per step: the TSP expert's labels with the selector's features."""


def _assumed_scale(text: str) -> str:
    """An ``--assumed`` value: ``matched`` or a positive noise scale (argparse reports anything else)."""
    import argparse

    if text != "matched":
        try:
            ok = float(text) > 0
        except ValueError:
            ok = False
        if not ok:
            raise argparse.ArgumentTypeError(f"{text!r} is neither 'matched' nor a positive noise scale (e.g. 1, 2)")
    return text


def _estimate_arguments(p) -> None:
    p.add_argument("--data", required=True, help="the --out folder of `wtfg run search` (its MCAP logs)")
    p.add_argument("--noise-scales", type=float, nargs="+", default=[1.0, 2.0, 4.0],
                   help="sensor noise scales (default: %(default)s)")
    p.add_argument("--dropouts", type=float, nargs="+", default=[0.0, 0.5, 0.8],
                   help="probabilities of dropping a reading (default: %(default)s)")
    p.add_argument("--assumed", nargs="+", default=["matched", "1"], type=_assumed_scale,
                   help="noise the graph assumes: matched or a scale (default: %(default)s)")
    p.add_argument("--by", choices=("estimator", "group"), default="group",
                   help="one row per estimator or per group of estimators (default: %(default)s)")
    p.add_argument("--discovered-only", action="store_true", help="judge targets only once sighted")
    p.add_argument("--seed", type=int, default=0, help="seed of the dropout (default: %(default)s)")
    p.add_argument("--replicates", type=int, default=1,
                   help="Monte-Carlo replicates of each run, each with fresh sensor noise on the true readings; "
                        "with more than one the table adds the run-level NEES interval (nees_mc_*), the one that "
                        "holds for a time-averaged NEES (default: %(default)s: the recorded readings)")
    p.add_argument("--consistent", action="store_true",
                   help="re-run the estimators in their consistent configuration (graph options "
                        "CONSISTENT_ESTIMATION: cross-covariances tracked, exact motion stopping at the walls, layout "
                        "priors, the measured LiDAR noise) instead of the one they were recorded with")
    p.add_argument("--process-std", type=float, default=None,
                   help="re-run with this process noise std [m per step] for the drone, the ground robot and the "
                        "ground-frame targets (default: as recorded, or as --consistent sets it)")


def _estimate(args, out, progress):
    from wtfg.tasks.search.consistency import estimate_search

    assumed = [None if a == "matched" else float(a) for a in args.assumed]
    if args.replicates < 1:
        raise ValueError(f"--replicates must be >= 1, got {args.replicates}")
    from wtfg.tasks.search.config import CONSISTENT_ESTIMATION

    options = dict(CONSISTENT_ESTIMATION) if args.consistent else {}
    if args.process_std is not None:
        if not args.process_std > 0:
            raise ValueError(f"--process-std must be > 0, got {args.process_std}")
        options.update({k: args.process_std for k in ("drone_process_std", "ground_process_std",
                                                        "relative_process_std")})
    return estimate_search(args.data, out, noise_scales=args.noise_scales, dropouts=args.dropouts,
                           assumed_scales=assumed, by=args.by, discovered_only=args.discovered_only, seed=args.seed,
                           replicates=args.replicates, graph_options=options, progress=progress)


def _estimate_report(s, args) -> list[str]:
    rows = s["rows"]
    mc = rows[0].get("replicates", 1) > 1
    keys = [k for k in ("group", "estimator", "noise_scale", "dropout", "assumed_scale", "rmse", "nees_mean",
                        *(("nees_mc_low", "nees_mc_high") if mc else ()), "nis_mean", "nis_low", "nis_high")
            if k in rows[0]]
    lines = [f"wtfg estimate search: {len(rows)} rows from the runs in {args.data}",
             "  " + "  ".join(f"{k:>13}" for k in keys)]
    lines += ["  " + "  ".join(f"{r[k]:>13.4g}" if isinstance(r[k], float) else f"{str(r[k]):>13}" for k in keys)
              for r in rows]
    lines.append(f"  {args.out}/consistency.json|csv|png")
    return lines


TASK = Task(
    name="search",
    summary="multi-robot search: a quadrotor charts, a ground robot collects (paper task 1)",
    description="A quadrotor charts a GxG occupancy grid from above; a ground robot with a LiDAR is the only one "
    "that can collect the targets (pymunk, PettingZoo). Policies: analytical (aicon, max-grad, tsp-planner), "
    "privileged (tsp-optimum, seen-oracle) and the shipped task factors (rl, ld). Writes summary.json, one MCAP "
    "log per episode and episode.png (time-coloured trajectories over the drone's map).",
    configs={"env": SearchConfig, "graph": GraphConfig, "policy": PolicyConfig},
    episodes=lazy("wtfg.tasks.search.episodes:SearchEpisodes"),
    policies=POLICIES,
    learned=("rl", "ld"),
    metric="efficiency",
    metric_help="share of the step budget left when the last target is collected, 0 if one is left",
    sweeps=(Sweep("targets", (2, 4, 6, 8, 10), "generalisation", training=(2, 5), label="number of targets",
                  option="env.targets"),
            Sweep("obstacles", (0, 2, 4, 6), "ood", label="number of static obstacles", option="env.obstacles")),
    quick={"seeds": 2, "episodes": 1, "values": 2},
    end_to_end=END_TO_END,
    training=lazy("wtfg.tasks.search.training:TRAINING"),
    demos=Demonstrations(policy="tsp-planner", fields=DEMO_FIELDS,
                         expert="brute-force TSP over the discovered targets", episodes=10),
    evidence=lazy("wtfg.tasks.search.evidence:search_dataset"),
    estimate=Estimation(
        run=_estimate, add_arguments=_estimate_arguments, report=_estimate_report, out="runs/search_consistency",
        help="the search graph's position estimators on recorded `wtfg run search` runs: NEES, NIS",
        description="Re-runs the search graph's estimators on the MCAP logs of `wtfg run search --out DIR` with the "
        "sensor noise scaled and readings dropped (seeded), and reports RMSE, median error, NEES and NIS against "
        "their chi-square bounds. 'assumed' is the noise the graph assumes: matched (the scaled one) or a fixed "
        "scale (1: the graph keeps its nominal noise). --replicates R re-runs each log R times with fresh noise "
        "(Monte-Carlo runs); --consistent re-runs the estimators with their cross-covariances tracked and the "
        "motion, priors and LiDAR error measured on recorded runs. Writes consistency.json, .csv and .png to --out."),
    models=Path(__file__).parent / "models",
    replay_graph=lazy("wtfg.tasks.search.episodes:graph_from_metadata"),
    smoke={"env": {"targets": 2, "max_steps": 40}},
)
