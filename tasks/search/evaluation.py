"""The search task under the evaluation protocol (``wtfg eval search`` once registered in
``wtfg.evaluation.TASKS`` as ``"search": "wtfg.tasks.search.evaluation:EVALUATION"``).

Methods: the policies that need no learning (:data:`wtfg.tasks.search.policies.POLICIES`) and the
shipped task factors ``rl`` and ``ld`` (:data:`~wtfg.tasks.search.policies.LEARNED`) and the shipped
end-to-end baselines (:data:`wtfg.end_to_end.KINDS`).
Metrics: ``efficiency`` (the main one), ``all_found``, ``found_fraction``, ``steps``, ``return``.
Sweeps (paper fig. 3d-e): the number of targets (generalisation; the shipped task factors were
trained on 2-5, the paper's on 2-6) and the number of static obstacles (out of distribution).
"""

from __future__ import annotations

import dataclasses

from wtfg.tasks.search.policies import LEARNED, POLICIES

from wtfg.end_to_end import KINDS
from wtfg.evaluation import EpisodeSpec, Sweep, TaskEvaluation


def run_episode(spec: EpisodeSpec) -> dict:
    """One search episode under ``spec``'s method and condition (5 targets, no obstacles by default)."""
    import torch
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.experiment import run_episode as episode

    torch.set_num_threads(1)
    env = SearchConfig()
    if spec.condition == "targets":
        env = dataclasses.replace(env, targets=int(spec.value))
    elif spec.condition == "obstacles":
        env = dataclasses.replace(env, obstacles=int(spec.value))
    if spec.method in KINDS:
        from wtfg.tasks.search.training import SearchDirectEnv

        from wtfg.learning import run_direct_episode

        info = run_direct_episode("search", spec.method, spec.env_seed,
                                  env=SearchDirectEnv(targets=(env.targets,), env=env))
        return {"efficiency": info["efficiency"], "all_found": float(info["found"] == info["targets"]),
                "found_fraction": info["found"] / info["targets"], "steps": float(info["steps"]),
                "return": info["return"]}
    m = episode(spec.method, spec.env_seed, env).metrics
    return {"efficiency": m.efficiency, "all_found": float(m.all_found_at is not None),
            "found_fraction": m.found / m.targets, "steps": float(m.steps), "return": m.episode_return}


EVALUATION = TaskEvaluation(
    name="search", methods=tuple(POLICIES) + LEARNED + KINDS, run_episode=run_episode, metric="efficiency",
    sweeps=(Sweep("targets", (2, 4, 6, 8, 10), "generalisation", training=(2, 5), label="number of targets"),
            Sweep("obstacles", (0, 2, 4, 6), "ood", label="number of static obstacles")),
    quick={"seeds": 2, "episodes": 1, "values": 2},
)
