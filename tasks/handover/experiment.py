"""``wtfg run handover`` and ``wtfg demos handover``: seeded episodes, metrics, logs and pictures.

:func:`run_handover` runs episodes of one policy (``aicon``: steepest path; ``expert``: the scripted
expert; ``ld``, ``rl``: the learned selectors) through the handover graph and writes
``summary.json`` (success rate, steps, per-episode records, env steps/s, graph step time), one
MCAP log per episode (sensors, actions, ground truth, beliefs, goal costs, gradient paths and the
policy's candidates and choices; Foxglove opens them) and a path plot per episode for the first
``plots`` episodes (plus an off-screen snapshot where robosuite can render). :func:`record_demos`
runs the expert and stores every step's candidate directions with the NNLS soft label of the
demonstrated direction in ``demos.npz``.
Episode ``i`` uses seed ``seed + i`` (scenario, expert handover point): same seed, same result.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from wtfg.tasks.handover.env import EnvConfig, HandoverEnv
from wtfg.tasks.handover.layout import ARMS

from wtfg.config import option

POLICIES = ("aicon", "expert", "ld", "rl")


@dataclass(frozen=True)
class RunConfig:
    """What to run (each one a ``wtfg run handover`` / ``wtfg demos handover`` flag)."""

    episodes: int = option(10, "number of seeded episodes")
    seed: int = option(0, "seed of the first episode (episode i uses seed + i)")
    log: bool = option(True, "write one MCAP log per episode")
    plots: int = option(3, "draw the path plot (and snapshot, if rendering) of the first this many episodes")
    checkpoint: str = option("", "model.pt of a trained selector for --policy ld or rl (default: the shipped one)")


def _make_policy(kind: str, driver, checkpoint: str = ""):
    from wtfg.tasks.handover.policies import AiconPolicy, ExpertPolicy

    if kind not in POLICIES:
        raise ValueError(f"unknown handover policy {kind!r}: choose one of {', '.join(POLICIES)}")
    if kind == "ld":
        from wtfg.tasks.handover.learned import SelectorPolicy, selector

        from wtfg.models import load_policy

        return SelectorPolicy(load_policy(selector, "handover", "ld", checkpoint or None))
    if kind == "rl":
        from wtfg.tasks.handover.rl import JointSelectorPolicy, joint_selector

        from wtfg.models import load_policy

        return JointSelectorPolicy(load_policy(joint_selector, "handover", "rl", checkpoint or None))
    return AiconPolicy() if kind == "aicon" else ExpertPolicy(driver)


def _policy_messages(record) -> dict:
    out = {}
    for arm, cand in record.candidates.items():
        msg = {"directions": cand.directions, "valid": cand.valid, "gated_gradients": cand.gradients,
               "choice": -1 if record.choice.get(arm) is None else int(record.choice[arm]),
               "command": record.commands.get(arm, np.zeros(3))}
        lab = record.labels.get(arm)
        if arm in record.labels:
            msg["label"] = np.zeros(7) if lab is None else lab.label
            msg["label_residual"] = -1.0 if lab is None else lab.residual
        out[f"/policy/{arm}"] = msg
    return out


class _LoggedPolicy:
    """Wraps a policy so each step's candidates and choices go to the run log."""

    def __init__(self, policy, writer):
        self.policy, self.writer = policy, writer

    def __call__(self, graph, result, previous):
        out = self.policy(graph, result, previous)
        if self.writer is not None:
            for topic, msg in _policy_messages(self.policy.records[-1]).items():
                self.writer.write(topic, result.step, msg)
        return out


def _scenario_record(sc) -> dict:
    return {"condition": sc.condition, "object": sc.object_kind, "object_xy": list(sc.object_xy),
            "yaw_offsets": list(sc.yaw_offsets),
            "obstacles": [{"name": b.name, "center": list(b.center), "half_size": list(b.half_size)}
                          for b in sc.obstacles]}


def run_episode(graph, driver, policy, seed: int, *, writer=None):
    """One episode; returns ``(rollout, record)`` with the per-episode record of ``summary.json``."""
    from wtfg.loop import run

    t0 = time.perf_counter()
    rollout = run(graph, driver, _LoggedPolicy(policy, writer), steps=driver.env.config.horizon + 1, seed=seed,
                  writer=writer, stop=lambda f, r: bool(f.ground_truth["success"]))
    wall = time.perf_counter() - t0
    last = rollout.frames[-1]
    success = bool(last.ground_truth["success"])
    giver_grasped = any(bool(f.ground_truth["grasping"][0]) for f in rollout.frames)
    gp = last.ground_truth["grasp_points"][1]
    rec = {"seed": seed, "success": success, "steps": int(driver.steps), "giver_grasped": giver_grasped,
           "final_receiver_grasp_distance": float(np.linalg.norm(last.ground_truth["ee_pos"][1] - gp)),
           "wall_s": wall, "sim_s": driver.sim_time,
           "graph_step_ms_median": 1e3 * float(np.median(rollout.step_times)),
           "scenario": _scenario_record(driver.info["scenario"])}
    if any(r.choice for r in policy.records):
        from wtfg.tasks.handover.candidates import CANDIDATE_NAMES

        rec["choices"] = {arm: {CANDIDATE_NAMES[k]: int(sum(1 for r in policy.records if r.choice.get(arm) == k))
                                for k in range(len(CANDIDATE_NAMES))} for arm in ARMS}
    return rollout, rec


def _episodes(policy_kind: str, env_config: EnvConfig, run: RunConfig, out: Path, *, progress: bool, on_episode=None,
              env: HandoverEnv | None = None):
    from wtfg.tasks.handover.driver import HandoverDriver
    from wtfg.tasks.handover.graph import build_graph
    from wtfg.tasks.handover.plots import plot_episode, save_snapshot

    from wtfg import __version__
    from wtfg.runlog import RunLogWriter

    if run.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {run.episodes}")
    out.mkdir(parents=True, exist_ok=True)
    own_env = env is None
    if env is None:
        env = HandoverEnv(env_config)
    elif env.config != env_config:
        raise ValueError(f"the environment given was built for {env.config}, not {env_config}")
    driver = HandoverDriver(env)
    policy = _make_policy(policy_kind, driver, run.checkpoint)
    driver.on_reset = policy.reset
    graphs: dict[str, object] = {}
    records, files = [], {"logs": [], "plots": [], "snapshots": []}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=run.episodes, unit="episode", desc=f"handover {policy_kind}")
    try:
        for i in range(run.episodes):
            seed = run.seed + i
            from wtfg.tasks.handover.conditions import sample_scenario

            kind = sample_scenario(np.random.default_rng(seed), env_config.condition, env_config.obstacles).object_kind
            if kind not in graphs:
                graphs[kind] = build_graph(object_kind=kind).build()
            meta = {"task": "handover", "policy": policy_kind, "seed": str(seed), "wtfg": __version__,
                    "env": json.dumps(dataclasses.asdict(env_config))}
            writer = RunLogWriter(out / f"episode_{i:03d}.mcap", metadata=meta, dt=0.05) if run.log else None
            try:
                rollout, rec = run_episode(graphs[kind], driver, policy, seed, writer=writer)
            finally:
                if writer is not None:
                    writer.close()
            if writer is not None:
                files["logs"].append(str(writer.path))
            if i < run.plots:
                outcome = "success" if rec["success"] else "failure"
                title = f"{policy_kind}, seed {seed}: {outcome} after {rec['steps']} steps"
                png = plot_episode(rollout.frames, driver.info["scenario"], out / f"episode_{i:03d}.png", title)
                files["plots"].append(str(png))
                if env_config.render_offscreen:
                    files["snapshots"].append(str(save_snapshot(env.render(), out / f"episode_{i:03d}_snapshot.png")))
            if on_episode is not None:
                on_episode(i, rollout, rec, policy)
            records.append(rec)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{sum(r['success'] for r in records)}/{len(records)}")
    finally:
        if bar is not None:
            bar.close()
        if own_env:
            env.close()
    return records, files


def _summary(policy_kind, env_config, run, records, files) -> dict:
    steps = sum(r["steps"] for r in records)
    sim = sum(r["sim_s"] for r in records)
    return {
        "task": "handover", "policy": policy_kind, "condition": env_config.condition,
        "obstacles": env_config.obstacles, "episodes": len(records), "seed": run.seed,
        "success_rate": float(np.mean([r["success"] for r in records])),
        "successes": int(sum(r["success"] for r in records)),
        "giver_grasp_rate": float(np.mean([r["giver_grasped"] for r in records])),
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "env_steps_per_s": steps / sim if sim > 0 else float("nan"),
        "graph_step_ms_median": float(np.median([r["graph_step_ms_median"] for r in records])),
        "timing_note": "wall-clock figures from this run's machine (the project's dev machine is a shared 2-core box)",
        "files": files, "per_episode": records,
    }


def run_handover(policy: str, env_config: EnvConfig, run: RunConfig, out: Path, *, progress: bool = False,
                 env: HandoverEnv | None = None) -> dict:
    """Run ``run.episodes`` episodes of ``policy`` and write ``summary.json`` (returned) into ``out``.

    ``env``: reuse this environment (built with ``env_config``) instead of creating one.
    """
    records, files = _episodes(policy, env_config, run, out, progress=progress, env=env)
    summary = _summary(policy, env_config, run, records, files)
    _write_json(out / "summary.json", summary)
    return summary


def record_demos(env_config: EnvConfig, run: RunConfig, out: Path, *, progress: bool = False,
                 env: HandoverEnv | None = None) -> dict:
    """Record expert demonstrations with soft labels into ``out/demos.npz``; returns ``summary.json``'s content.

    ``demos.npz`` holds one row per (episode, step, arm) where the expert moved the arm:
    ``episode``, ``step``, ``arm`` (0 giver, 1 receiver), ``success`` (of the episode),
    ``directions`` ``(N, 7, 3)``, ``valid`` ``(N, 7)``, ``features`` ``(N, 31)`` (see
    :meth:`Candidates.features`), ``context`` ``(N, 14)`` (own and teammate end-effector, object,
    own grasp, reach, obstacle distance and proximity estimates, and the arm id), ``command`` ``(N, 3)``,
    ``weights`` and ``label`` ``(N, 7)`` and ``residual`` ``(N,)``.
    """
    rows: dict[str, list] = {k: [] for k in ("episode", "step", "arm", "success", "directions", "valid", "features",
                                             "context", "command", "weights", "label", "residual")}

    def collect(i, rollout, rec, policy):
        for r, res in zip(policy.records, rollout.results):
            b = {k: v.mean.numpy() for k, v in res.beliefs.items()}
            for a, arm in enumerate(ARMS):
                lab = r.labels.get(arm)
                if lab is None:
                    continue
                s, o = ("g", "r") if a == 0 else ("r", "g")
                cand = r.candidates[arm]
                ctx = np.concatenate([b[f"ee_{s}"], b[f"ee_{o}"], b["object"], b[f"grasp_{s}"], b[f"reach_{s}"],
                                      b[f"obsdist_{s}"], b[f"prox_{s}"], [a]])
                for k, v in (("episode", i), ("step", r.step), ("arm", a), ("success", rec["success"]),
                             ("directions", cand.directions.numpy()), ("valid", cand.valid.numpy()),
                             ("features", cand.features()), ("context", ctx), ("command", r.commands[arm]),
                             ("weights", lab.weights), ("label", lab.label), ("residual", lab.residual)):
                    rows[k].append(v)

    records, files = _episodes("expert", env_config, run, out, progress=progress, on_episode=collect, env=env)
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    tmp = out / "demos.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out / "demos.npz")
    summary = _summary("expert", env_config, run, records, files)
    res = arrays["residual"]
    summary["demos"] = {
        "file": str(out / "demos.npz"), "labelled_rows": int(len(res)),
        "label_residual_median": float(np.median(res)) if len(res) else float("nan"),
        "label_residual_p90": float(np.quantile(res, 0.9)) if len(res) else float("nan"),
        "label_fraction_residual_below_0.1": float(np.mean(res < 0.1)) if len(res) else float("nan"),
    }
    _write_json(out / "summary.json", summary)
    return summary


def _write_json(path: Path, value) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=2))
    tmp.replace(path)
