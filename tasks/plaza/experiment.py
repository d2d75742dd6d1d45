"""``wtfg estimate plaza``: recursive estimation over a Plaza dataset, against ground truth,
dead reckoning and the GTSAM batch bound; writes summary.json, an MCAP log of beliefs and a PNG."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from wtfg.tasks.plaza.data import PlazaDataset, load_plaza
from wtfg.tasks.plaza.driver import ACTION, PlazaDriver
from wtfg.tasks.plaza.graphs import PlazaConfig, build_graph, odometry_model

from wtfg.components import RecursiveEstimator
from wtfg.config import option
from wtfg.consistency import nees_stats
from wtfg.estimation import SmoothedTrack


@dataclass(frozen=True)
class RunConfig:
    """What to run (each one a ``wtfg estimate plaza`` option)."""

    seconds: float = option(0.0, "use only the first this many seconds of the dataset (0: all)")
    batch: bool = option(True, "also run GTSAM batch smoothing of the same models, the offline bound "
                             "(native GTSAM factors; about 3 minutes on the whole of Plaza1 with the scale and "
                             "the heading drift profiled)")
    log: bool = option(True, "write the MCAP log of beliefs")
    interpolate: bool = option(True, "fuse each range at the pose of its own time (the odometry reading around it "
                                     "split there; PlazaDriver)")
    smoothed: bool = option(True, "also report the fixed-lag smoothed track: each frame's estimate once --lag later "
                                  "frames are fused (a recursive estimate, delayed by the lag)")


def frame_dead_reckoning(driver: PlazaDriver, model) -> np.ndarray:
    """``(F, 3)`` the process model integrated over the frames from the start pose (a heading drift state at 0)."""
    x = torch.as_tensor(model.state(driver.dataset.start_pose), dtype=torch.float64).reshape(1, -1)
    out = [x[0].clone()]
    with torch.no_grad():
        for frame in list(driver.frames())[1:]:
            if ACTION in frame.actions:
                x = model.predict(x, torch.as_tensor(frame.actions[ACTION], dtype=torch.float64).reshape(1, 2))
            out.append(x[0].clone())
    return torch.stack(out).numpy()[:, :3]


def _rmse(est: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=1))))


def run_plaza(dataset="Plaza1", graph="localisation", *, bias=False, scale=None, out=None,
              config: PlazaConfig | None = None, run: RunConfig | None = None, progress=False) -> dict:
    """Run one experiment (``dataset``: a name, a path or a :class:`PlazaDataset`).

    Returns the summary (also written to ``out/summary.json`` when ``out``)."""
    from wtfg.loop import run as run_loop

    config, run = config or PlazaConfig(), run or RunConfig()
    ds = dataset if isinstance(dataset, PlazaDataset) else load_plaza(dataset)
    if run.seconds > 0:
        ds = ds.prefix(run.seconds)
    driver = PlazaDriver(ds, interpolate=run.interpolate)
    spec = build_graph(ds, graph, bias=bias, scale=scale, config=config)
    scale = "scale" in spec.of_kind(RecursiveEstimator)  # the graph's default where not given
    world = spec.build()
    robot = world.estimators["robot"]
    track = SmoothedTrack(robot, robot.spec.lag) if run.smoothed and robot.spec.lag else None
    out = None if out is None else Path(out)
    writer = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    if out is not None and run.log:
        from wtfg.runlog import RunLogWriter

        meta = {"task": "plaza", "dataset": ds.name, "graph": graph, "bias": str(bias), "scale": str(scale),
                "config": json.dumps(asdict(config))}
        writer = RunLogWriter(out / "beliefs.mcap", metadata=meta, dt=max(ds.duration / len(driver), 1e-3))
    t0 = time.perf_counter()
    try:
        roll = run_loop(world, driver, None, steps=len(driver), writer=writer, progress=progress, on_step=track)
    finally:
        if writer is not None:
            writer.close()
    wall = time.perf_counter() - t0
    truth = np.array([f.ground_truth["robot"] for f in roll.frames])
    est = np.array([r.beliefs["robot"].mean[:2].numpy() for r in roll.results])
    covs = np.array([r.beliefs["robot"].cov[:2, :2].numpy() for r in roll.results])
    model = odometry_model(config)
    dr = frame_dead_reckoning(driver, model)
    n_odo, n_rng = len(ds.odometry), len(ds.ranges)
    est_time = float(np.sum(roll.step_times))
    final = roll.results[-1].beliefs
    summary = {
        "dataset": ds.name, "graph": graph, "bias": bias, "scale": scale, "seconds_of_data": ds.duration,
        "frames": len(roll.frames), "odometry": n_odo, "ranges": n_rng,
        "estimators": len(world.estimators),
        "rmse": {"recursive": _rmse(est, truth), "dead_reckoning": _rmse(dr[:, :2], truth)},
        "final_error": {"recursive": float(np.linalg.norm(est[-1] - truth[-1])),
                        "dead_reckoning": float(np.linalg.norm(dr[-1, :2] - truth[-1]))},
        "nees": nees_stats(est - truth, covs),
        "run_time_s": wall, "estimation_time_s": est_time,
        "frames_per_s": len(roll.frames) / est_time, "measurements_per_s": (n_odo + n_rng) / est_time,
        "config": asdict(config),
    }
    # the dataset's own dead-reckoned path (DRp), at the odometry frames
    odo_rows = np.array([i for i, f in enumerate(roll.frames) if not f.measurements])  # the start and the readings
    summary["rmse"]["dataset_DRp"] = _rmse(ds.dead_reckoning[: len(odo_rows), 1:3], truth[odo_rows])
    if track is not None:
        track.finish()
        smoothed = np.array([b.mean[:2].numpy() for b in track.beliefs])
        summary["smoothed"] = {"delay_frames": track.delay, "rmse": _rmse(smoothed, truth),
                               "nees": nees_stats(smoothed - truth, np.array([b.cov[:2, :2].numpy()
                                                                              for b in track.beliefs]))}
    if "bias" in final:
        summary["bias_estimate"] = float(final["bias"].mean[0])
    if "scale" in final:
        summary["scale_estimate"] = float(final["scale"].mean[0])
    if final["robot"].mean.numel() > 3:
        summary["heading_drift_estimate"] = float(final["robot"].mean[3])
    beacon_est = {n[len("beacon_"):]: b.mean.numpy() for n, b in final.items() if n.startswith("beacon_")}
    if beacon_est:
        summary["beacon_error"] = {k: float(np.linalg.norm(v - ds.beacons[int(k)])) for k, v in beacon_est.items()}
    batch = None
    if run.batch:
        from wtfg.tasks.plaza.batch import batch_smooth

        batch = batch_smooth(spec, driver, dr)
        summary["rmse"]["batch"] = _rmse(batch.positions, truth)
        summary["batch"] = {"iterations": batch.iterations, "error_initial": batch.error_initial,
                            "error_final": batch.error_final, "time_s": batch.seconds, "bias": batch.bias,
                            "scale": batch.scale, "heading_drift": batch.drift,
                            "beacon_error": {n: float(np.linalg.norm(v - ds.beacons[int(n[7:])]))
                                             for n, v in batch.beacons.items()}}
        summary["rmse_ratio_recursive_over_batch"] = summary["rmse"]["recursive"] / summary["rmse"]["batch"]
        if track is not None:
            summary["smoothed"]["rmse_ratio_over_batch"] = summary["smoothed"]["rmse"] / summary["rmse"]["batch"]
    if out is not None:
        summary["outputs"] = {"summary": str(out / "summary.json"), "plot": str(out / "plaza.png")}
        if run.log:
            summary["outputs"]["log"] = str(out / "beliefs.mcap")
        _plot(out / "plaza.png", ds, truth, dr, est, None if batch is None else batch.positions, beacon_est,
              f"{ds.name} {graph}{' + scale' if scale else ''}{' + bias' if bias else ''}: "
              f"RMSE {summary['rmse']['recursive']:.2f} m")
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def sweep_plaza(dataset="Plaza1", *, dropouts=(0.0, 0.5, 0.8, 0.95), range_stds=(None,), seconds: float = 0.0,
                bias: bool = False, scale: bool | None = None, seed: int = 0, progress: bool = False) -> list[dict]:
    """Localisation under range dropout and assumed range noise: one row per setting.

    Each row holds the dropout fraction, the range std the graph assumes (``None``: the default),
    the ranges kept, the recursive / dead-reckoning / batch RMSE and the NEES statistics.
    """
    from tqdm import tqdm

    ds = dataset if isinstance(dataset, PlazaDataset) else load_plaza(dataset)
    if seconds > 0:
        ds = ds.prefix(seconds)
    rows = []
    settings = [(d, s) for d in dropouts for s in range_stds]
    for drop, std in tqdm(settings, desc="plaza sweep", disable=not progress):
        config = PlazaConfig() if std is None else PlazaConfig(range_std=std)
        s = run_plaza(ds.drop_ranges(drop, seed), "localisation", bias=bias, scale=scale, config=config,
                      run=RunConfig(log=False))
        rows.append({"dropout": drop, "range_std": config.range_std, "ranges": s["ranges"],
                     "rmse_recursive": s["rmse"]["recursive"], "rmse_dead_reckoning": s["rmse"]["dead_reckoning"],
                     "rmse_batch": s["rmse"]["batch"], "nees_mean": s["nees"]["mean"],
                     "nees_inside_95": s["nees"]["fraction_inside_95"]})
    return rows


def _plot(path, ds, truth, dr, est, batch, beacon_est, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(truth[:, 0], truth[:, 1], "k-", lw=1.2, label="ground truth")
    ax.plot(dr[:, 0], dr[:, 1], "-", color="tab:orange", lw=0.8, label="dead reckoning")
    if batch is not None:
        ax.plot(batch[:, 0], batch[:, 1], "-", color="tab:green", lw=0.8, label="batch (GTSAM LM)")
    ax.plot(est[:, 0], est[:, 1], "-", color="tab:blue", lw=0.8, label="recursive estimate")
    b = np.array(list(ds.beacons.values()))
    ax.plot(b[:, 0], b[:, 1], "k^", ms=9, label="beacons (surveyed)")
    if beacon_est:
        e = np.array(list(beacon_est.values()))
        ax.plot(e[:, 0], e[:, 1], "bx", ms=9, mew=2, label="beacons (estimated)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
