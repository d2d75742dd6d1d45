"""``wtfg demos search``: the TSP expert's labelled demonstrations, for learning from demonstrations.

The TSP planner drives (it follows the expert), and every step records, per robot, the label the
expert gives (the goal and the gradient path to follow) with the features appendix B's selector
reads: the per-target gradient features ``∇_a g_k`` of the ground robot (first two components,
zero where a goal is unavailable), the availability mask, both robots' position estimates, the
occupancy map estimate and the sensor-noise scalar. Written as ``demos.npz`` (one row per step)
and ``demos.json`` (what each array holds, the options used).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from wtfg.tasks.search.env import SearchConfig
from wtfg.tasks.search.experiment import _build, run_episode
from wtfg.tasks.search.graph import GraphConfig
from wtfg.tasks.search.policies import PolicyConfig, TspExpert

FIELDS = {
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


def record_demos(episodes: int, seed: int, env: SearchConfig | None = None, graph: GraphConfig | None = None,
                 policy: PolicyConfig | None = None, out: Path | None = None, *, progress: bool = False) -> dict:
    """Record ``episodes`` expert episodes; returns the arrays (and writes them into ``out``)."""
    env, graph, policy = env or SearchConfig(), graph or GraphConfig(), policy or PolicyConfig()
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    env.check()
    built = _build(env, graph)
    names = built[1]
    rows: dict[str, list] = {k: [] for k in FIELDS}
    bar = range(episodes)
    if progress:
        from tqdm import tqdm

        bar = tqdm(bar, unit="episode", desc="search demos")
    for k in bar:
        tr = run_episode("tsp-planner", seed + k, env, graph, policy, keep=True, built=built)
        expert = TspExpert(names)
        for t, result in enumerate(tr.results):
            label = expert.label(result)[names.ground_action]
            paths = expert.path_labels(result)
            rows["episode"].append(k)
            rows["step"].append(t)
            rows["ground_label"].append(-1 if label is None else names.goals.index(label))
            gp = paths[names.ground_action]
            rows["ground_path"].append(-1 if gp is None else gp)
            rows["drone_path"].append(paths[names.drone_action])
            rows["gradients"].append(torch.stack([result.paths.goal_total(g, names.ground_action)[:2]
                                                  for g in names.goals]).numpy())
            rows["available"].append([result.goal_available[g] for g in names.goals])
            rows["ground"].append(result.beliefs[names.ground].mean.numpy())
            rows["drone"].append(result.beliefs[names.drone].mean.numpy())
            rows["occupancy"].append(torch.cat([result.beliefs[b].mean for b in names.occupancy]).numpy())
            rows["sensor_noise"].append(env.sensor_noise)
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "demos.npz", **arrays)
        meta = {"task": "search", "expert": "brute-force TSP over the discovered targets", "fields": FIELDS,
                "goals": list(names.goals), "rows": int(len(arrays["step"])),
                "options": {"episodes": episodes, "seed": seed, "env": asdict(env), "graph": asdict(graph),
                            "policy": asdict(policy)}}
        (out / "demos.json").write_text(json.dumps(meta, indent=2))
    return arrays
