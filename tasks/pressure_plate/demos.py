"""``wtfg demos pressure-plate``: the E.3 expert's labelled demonstrations (for LD and the KNN baseline).

The expert policy drives, and every step records, per ground robot, the expert's label (the
target and the gradient path to follow) with the features the KNN baseline reads
(:func:`wtfg.tasks.pressure_plate.knn.robot_features`) and appendix B's gradient features (the
first two components of ``∇_a g_k`` for each of the robot's four goals, zero where a goal is
unavailable, and the availability mask). Written as ``demos.npz`` (one row per step and robot)
and ``demos.json`` (what each array holds, the options used).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from wtfg.tasks.pressure_plate.env import PressurePlateConfig
from wtfg.tasks.pressure_plate.expert import PressurePlateExpert
from wtfg.tasks.pressure_plate.graph import TARGETS, GraphConfig
from wtfg.tasks.pressure_plate.knn import FEATURES, KnnClassifier, robot_features
from wtfg.tasks.pressure_plate.policies import PolicyConfig

FIELDS = {
    "episode": "episode index",
    "step": "step within the episode",
    "robot": "ground robot index",
    "label": "the target the expert assigns (index into targets)",
    "path": "index of the labelled goal's steepest path among result.paths.for_action(robot action) (-1: none)",
    "features": f"({len(FEATURES)},) the KNN features: " + ", ".join(FEATURES),
    "gradients": "(4, 2) ∇_a g_k of the robot's four goals into its action (0 where unavailable)",
    "available": "(4,) whether each of the robot's goals is available",
    "stage": "the true stage of the episode at that step",
}


def record_demos(episodes: int, seed: int, env: PressurePlateConfig | None = None, graph: GraphConfig | None = None,
                 policy: PolicyConfig | None = None, out: Path | None = None, *, built=None,
                 progress: bool = False) -> dict[str, np.ndarray]:
    """Record ``episodes`` expert episodes (seeds ``seed + k``); returns the arrays (and writes them into ``out``)."""
    from wtfg.tasks.pressure_plate.experiment import build, run_episode

    env, graph, policy = env or PressurePlateConfig(), graph or GraphConfig(), policy or PolicyConfig()
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    env.check()
    built = built or build(env, graph)
    names = built[1]
    expert = PressurePlateExpert(names, env.plate_radius)
    rows: dict[str, list] = {k: [] for k in FIELDS}
    bar = range(episodes)
    if progress:
        from tqdm import tqdm

        bar = tqdm(bar, unit="episode", desc="pressure-plate demos")
    for k in bar:
        tr = run_episode("expert", seed + k, env, graph, policy, keep=True, built=built)
        for t, result in enumerate(tr.results):
            labels = expert.labels(result)
            paths = expert.path_labels(result)
            feats = robot_features(result, names)
            for i, action in enumerate(names.actions):
                rows["episode"].append(k)
                rows["step"].append(t)
                rows["robot"].append(i)
                rows["label"].append(int(labels[i]))
                rows["path"].append(-1 if paths[action] is None else paths[action])
                rows["features"].append(feats[i])
                rows["gradients"].append(torch.stack([
                    result.paths.goal_total(g, action)[:2] if result.goal_available[g] else torch.zeros(2,
                    dtype=torch.float64) for g in names.goals[i]]).numpy())
                rows["available"].append([result.goal_available[g] for g in names.goals[i]])
                rows["stage"].append(tr.stages[t])
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "demos.npz", **arrays)
        meta = {"task": "pressure-plate", "expert": "appendix E.3 assignment rules", "fields": FIELDS,
                "targets": list(TARGETS), "features": list(FEATURES), "rows": int(len(arrays["step"])),
                "options": {"episodes": episodes, "seed": seed, "env": asdict(env), "graph": asdict(graph),
                            "policy": asdict(policy)}}
        (out / "demos.json").write_text(json.dumps(meta, indent=2))
    return arrays


def load_demos(path) -> dict[str, np.ndarray]:
    """The arrays of a ``demos.npz``; raises ``ValueError`` naming a missing field."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    missing = [k for k in ("features", "label") if k not in arrays]
    if missing:
        raise ValueError(f"{path}: not a pressure-plate demos file (missing {missing}); "
                         "record one with `wtfg demos pressure-plate`")
    if arrays["features"].shape[1:] != (len(FEATURES),):
        raise ValueError(f"{path}: features have shape {arrays['features'].shape}, expected (M, {len(FEATURES)})")
    return arrays


def fit_knn(arrays: dict[str, np.ndarray], k: int = 5) -> KnnClassifier:
    """A :class:`KnnClassifier` fitted on the demonstrations' features and labels."""
    return KnnClassifier(k).fit(arrays["features"], arrays["label"])
