"""The handover under the evaluation protocol (``wtfg eval handover``).

Methods: steepest-path AICON, the scripted expert, the shipped LD and RL selectors and the end-to-end
baselines (:data:`wtfg.end_to_end.KINDS`, on :class:`~wtfg.tasks.handover.direct.HandoverDirectEnv`)
whose model is shipped in ``tasks/handover/models/`` (:data:`SHIPPED`). Metrics:
``success`` (the main one), ``steps``, ``giver_grasped``, the receiver's final distance to its
grasp point. Sweeps (paper fig. 3d–e, table ``tab:handover_eval_conditions``): the number of box
obstacles (generalisation; training used one) and each out-of-distribution condition.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from wtfg.tasks.handover.conditions import CONDITIONS
from wtfg.tasks.handover.experiment import POLICIES

from wtfg.end_to_end import KINDS
from wtfg.evaluation import EpisodeSpec, Sweep, TaskEvaluation
from wtfg.models import shipped_model

SHIPPED = tuple(m for m in KINDS if shipped_model("handover", m).is_file())
"""The end-to-end baselines with a shipped model (the others need ``wtfg train handover`` first)."""


def run_episode(spec: EpisodeSpec) -> dict:
    """One handover episode under ``spec``'s method and condition."""
    import logging

    import torch
    from wtfg.tasks.handover.env import EnvConfig
    from wtfg.tasks.handover.experiment import RunConfig, run_handover

    torch.set_num_threads(1)
    logging.getLogger("robosuite").setLevel(logging.ERROR)
    env = EnvConfig()
    if spec.condition == "obstacles":
        env = EnvConfig(obstacles=int(spec.value))
    elif spec.condition == "ood":
        env = EnvConfig(condition=str(spec.value))
    if spec.method in KINDS:
        from wtfg.tasks.handover.direct import HandoverDirectEnv

        from wtfg.learning import run_direct_episode

        direct = HandoverDirectEnv(env)
        try:
            info = run_direct_episode("handover", spec.method, spec.env_seed, env=direct)
        finally:
            direct.close()
        return {"success": float(info["success"]), "steps": float(info["steps"]),
                "giver_grasped": float(info["giver_grasped"]), "receiver_distance": info["receiver_distance"]}
    with tempfile.TemporaryDirectory() as tmp:
        s = run_handover(spec.method, env, RunConfig(episodes=1, seed=spec.env_seed, log=False, plots=0), Path(tmp))
    r = s["per_episode"][0]
    return {"success": float(r["success"]), "steps": float(r["steps"]), "giver_grasped": float(r["giver_grasped"]),
            "receiver_distance": float(r["final_receiver_grasp_distance"])}


EVALUATION = TaskEvaluation(
    name="handover", methods=POLICIES + SHIPPED, run_episode=run_episode, metric="success",
    sweeps=(Sweep("obstacles", (1, 2, 3, 4), "generalisation", training=(1, 1), label="number of box obstacles"),
            Sweep("ood", tuple(c for c in CONDITIONS if c != "in_distribution"), "ood",
                  label="out-of-distribution condition")),
    quick={"seeds": 2, "episodes": 1, "values": 2},
)
