"""The CMU Plaza range-only datasets as a :class:`wtfg.task.Task` that only estimates (``wtfg estimate plaza``).

A real wheeled robot's odometry and ultra-wideband ranges to four beacons (shipped in the gtsam
wheel), fed to a planar pose estimator through :class:`~wtfg.tasks.plaza.driver.PlazaDriver`;
see :mod:`wtfg.tasks.plaza.experiment`.
"""

from __future__ import annotations

from wtfg.task import Estimation, Task


def _add_arguments(p) -> None:
    import argparse

    from wtfg.tasks.plaza.experiment import RunConfig
    from wtfg.tasks.plaza.graphs import GRAPHS, PlazaConfig

    from wtfg.cli.options import add_config_arguments

    p.add_argument("--dataset", default="Plaza1",
                   help="Plaza1, Plaza2 or a path to a Plaza .mat file (default: %(default)s)")
    p.add_argument("--graph", choices=GRAPHS, default="localisation",
                   help="localisation (known beacons) or slam (beacons estimated) (default: %(default)s)")
    p.add_argument("--bias", action="store_true", help="estimate an additive range bias with its own estimator")
    p.add_argument("--scale", action=argparse.BooleanOptionalAction, default=None,
                   help="estimate the range scale (measured range / distance) with its own estimator; the Plaza "
                        "radios read 7 %% long (default: on for localisation; for slam the known --range-gain)")
    add_config_arguments(p, PlazaConfig)
    add_config_arguments(p, RunConfig)


def _run(args, out, progress):
    from wtfg.tasks.plaza.experiment import RunConfig, run_plaza
    from wtfg.tasks.plaza.graphs import PlazaConfig

    from wtfg.cli.options import config_from_args

    return run_plaza(args.dataset, args.graph, bias=args.bias, scale=args.scale, out=out,
                     config=config_from_args(PlazaConfig, args), run=config_from_args(RunConfig, args),
                     progress=progress)


def _report(s, args) -> list[str]:
    r = s["rmse"]
    est = "".join(f" + {k} estimator" for k in ("scale", "bias") if s.get(k))
    lines = [f"wtfg estimate plaza: {s['dataset']}, graph {s['graph']}{est}, "
             f"{s['seconds_of_data']:.0f} s of data, {s['odometry']} odometry readings + {s['ranges']} ranges",
             "  position RMSE vs ground truth [m]:",
             f"    recursive estimate     {r['recursive']:8.3f}",
             f"    dead reckoning (model) {r['dead_reckoning']:8.3f}    dataset's own DRp {r['dataset_DRp']:8.3f}"]
    if "batch" in r:
        ratio = s["rmse_ratio_recursive_over_batch"]
        lines.append(f"    GTSAM batch (bound)    {r['batch']:8.3f}    recursive / batch {ratio:.2f}")
    if "smoothed" in s:
        sm = s["smoothed"]
        ratio = f"    smoothed / batch {sm['rmse_ratio_over_batch']:.2f}" if "rmse_ratio_over_batch" in sm else ""
        band = sm["nees"].get("mean_bounds_95")
        if band is not None:
            band = f" in [{band[0]:.2f}, {band[1]:.2f}]: {'inside' if sm['nees']['mean_inside'] else 'outside'}"
        lines.append(f"    fixed-lag smoothed     {sm['rmse']:8.3f}{ratio}    (each frame's estimate "
                     f"{sm['delay_frames']} frames later; NEES {sm['nees']['mean']:.2f}{band or ''})")
    n = s["nees"]
    lines.append(f"  position NEES: mean {n['mean']:.2f} (2 if consistent), {100 * n['fraction_inside_95']:.1f} % "
                 f"inside the 95 % chi-square bounds [{n['bounds_95'][0]:.3f}, {n['bounds_95'][1]:.2f}]")
    if "mean_bounds_95" in n:
        lo, hi = n["mean_bounds_95"]
        lines.append(f"    95 % band of the mean for this run: [{lo:.2f}, {hi:.2f}] "
                     f"({n['effective_frames']:.0f} effective frames, errors correlated over "
                     f"{n['autocorrelation_frames']:.0f}): "
                     f"{'inside' if n['mean_inside'] else 'outside'}")
    if "scale_estimate" in s:
        lines.append(f"  range scale estimate: {s['scale_estimate']:.4f}")
    if "heading_drift_estimate" in s:
        batch = s.get("batch", {}).get("heading_drift")
        lines.append(f"  heading drift estimate: {1e3 * s['heading_drift_estimate']:.2f} mrad/m"
                     + ("" if batch is None else f" (batch {1e3 * batch:.2f})"))
    if "bias_estimate" in s:
        lines.append(f"  range bias estimate: {s['bias_estimate']:.3f} m")
    if "beacon_error" in s:
        lines.append("  beacon errors [m]: " + ", ".join(f"{k}: {v:.2f}" for k, v in s["beacon_error"].items()))
    lines.append(f"  run time {s['run_time_s']:.1f} s; {s['frames_per_s']:.0f} frames/s, "
                 f"{s['measurements_per_s']:.0f} measurements/s ({s['estimators']} estimators)")
    lines += [f"  {k}: {v}" for k, v in s.get("outputs", {}).items()]
    return lines


TASK = Task(
    name="plaza",
    summary="the CMU Plaza range-only datasets shipped in the gtsam wheel",
    estimate=Estimation(
        run=_run, add_arguments=_add_arguments, report=_report, out="runs/plaza",
        help="the CMU Plaza range-only datasets shipped in the gtsam wheel",
        description="Odometry and ultra-wideband ranges to four beacons of a real wheeled robot. Reports position "
        "RMSE against ground truth, dead reckoning and GTSAM batch smoothing of the same models, and NEES; writes "
        "summary.json, beliefs.mcap (Foxglove) and plaza.png to --out."),
)
