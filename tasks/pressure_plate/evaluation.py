"""The pressure plate under the evaluation protocol (``wtfg eval pressure-plate``).

Methods: steepest-path AICON, the appendix E.3 expert and the KNN baseline (fitted once per worker
process on ``knn_episodes`` expert episodes of the same team size, seeds 10⁶ + k, as
``wtfg run pressure-plate --policy knn`` does), the task factors ``rl`` and ``ld``
(:data:`~wtfg.tasks.pressure_plate.policies.LEARNED`) and the end-to-end baselines
(:data:`wtfg.end_to_end.KINDS`, on :class:`~wtfg.tasks.pressure_plate.training.PressurePlateDirectEnv`,
up to 6 robots) whose model is shipped in ``tasks/pressure_plate/models/`` (:data:`SHIPPED`).
Metrics: ``stage_fraction`` (the main one), ``success``, ``stage``, ``steps``, ``return``. Sweeps
(paper fig. 3d–e): the number of ground robots
(generalisation; the paper trained on 2–4) and static obstacles never seen in training (OOD).
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

from wtfg.tasks.pressure_plate.policies import LEARNED, POLICIES

from wtfg.end_to_end import KINDS
from wtfg.evaluation import EpisodeSpec, Sweep, TaskEvaluation
from wtfg.models import shipped_model

SHIPPED = tuple(m for m in LEARNED + KINDS if shipped_model("pressure-plate", m).is_file())
"""The learned methods with a shipped model (the others need ``wtfg train pressure-plate`` first)."""


@lru_cache(maxsize=8)
def _knn(env):
    from wtfg.tasks.pressure_plate.experiment import RunConfig, build, knn_classifier
    from wtfg.tasks.pressure_plate.graph import GraphConfig
    from wtfg.tasks.pressure_plate.policies import PolicyConfig

    graph = GraphConfig()
    return knn_classifier(RunConfig(policy="knn"), env, graph, PolicyConfig(), build(env, graph))


def run_episode(spec: EpisodeSpec) -> dict:
    """One pressure-plate episode under ``spec``'s method and condition (3 robots by default)."""
    import torch
    from wtfg.tasks.pressure_plate.env import PressurePlateConfig
    from wtfg.tasks.pressure_plate.experiment import run_episode as episode

    torch.set_num_threads(1)
    env = PressurePlateConfig()
    if spec.condition == "robots":
        env = dataclasses.replace(env, robots=int(spec.value))
    elif spec.condition == "obstacles":
        env = dataclasses.replace(env, obstacles=int(spec.value))
    if spec.method in KINDS:
        from wtfg.tasks.pressure_plate.training import PressurePlateDirectEnv

        from wtfg.learning import run_direct_episode

        info = run_direct_episode("pressure-plate", spec.method, spec.env_seed,
                                  env=PressurePlateDirectEnv(robots=(env.robots,), env=env))
        return {"stage_fraction": info["stage_fraction"], "success": float(info["success"]),
                "stage": float(info["stage"]), "steps": float(info["steps"]), "return": info["return"]}
    classifier = _knn(env) if spec.method == "knn" else None
    m = episode(spec.method, spec.env_seed, env, classifier=classifier).metrics
    return {"stage_fraction": m.stage_fraction, "success": float(m.success), "stage": float(m.stage),
            "steps": float(m.steps), "return": m.episode_return}


EVALUATION = TaskEvaluation(
    name="pressure-plate", methods=tuple(POLICIES) + SHIPPED, run_episode=run_episode, metric="stage_fraction",
    sweeps=(Sweep("robots", (2, 3, 4, 5, 6), "generalisation", training=(2, 4), label="number of ground robots"),
            Sweep("obstacles", (0, 2, 4), "ood", label="number of static obstacles")),
    quick={"seeds": 2, "episodes": 1, "values": 2},
)
