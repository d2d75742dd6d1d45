"""The evaluation protocol on the demo task (``wtfg eval demo``): small, fast, and a check of the machinery.

Methods: AICON's steepest rule at the demo's gain (``aicon``) and at a third of it
(``aicon-slow``). Metrics: ``success`` (the target reached within the step budget),
``efficiency`` (the fraction of the budget left when it was reached, 0 if never), final
distance and target-estimate error. Sweeps: the sighting period (generalisation; the demo's
default of 4 is the "training" value) and the range noise (out of distribution).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from wtfg.evaluation import EpisodeSpec, Sweep, TaskEvaluation

GAINS = {"aicon": 60.0, "aicon-slow": 20.0}


def run_episode(spec: EpisodeSpec) -> dict:
    """One demo episode under ``spec``'s method and condition."""
    from wtfg.demo import DemoConfig, PointRobotWorld, build_graph
    from wtfg.loop import run
    from wtfg.rules import Steepest

    config = DemoConfig(steps=200, seed=spec.env_seed, gain=GAINS[spec.method], stop_on_reach=True)
    if spec.condition == "sighting_every":
        config = dataclasses.replace(config, sighting_every=int(spec.value))
    elif spec.condition == "range_std":
        config = dataclasses.replace(config, range_std=float(spec.value))

    def reached(frame, _result=None):
        gt = frame.ground_truth
        return float(np.hypot(*(gt["target"] - gt["robot"]))) < config.reach_radius

    rollout = run(build_graph(config).build(), PointRobotWorld(config), Steepest(config.gain), steps=config.steps,
                  seed=config.seed, stop=reached)
    gt, belief = rollout.frames[-1].ground_truth, rollout.results[-1].beliefs
    hit = reached(rollout.frames[-1])
    return {"success": float(hit), "efficiency": (1.0 - rollout.steps / config.steps) if hit else 0.0,
            "steps": float(rollout.steps), "final_distance": float(np.hypot(*(gt["target"] - gt["robot"]))),
            "target_error": float(np.hypot(*(belief["target"].mean.numpy() - gt["target"])))}


EVALUATION = TaskEvaluation(
    name="demo", methods=tuple(GAINS), run_episode=run_episode, metric="efficiency",
    sweeps=(Sweep("sighting_every", (1, 2, 4, 8, 16), "generalisation", training=(4, 4),
                  label="range-bearing sensor period [steps]"),
            Sweep("range_std", (0.02, 0.1, 0.3), "ood", label="range noise [m]")),
    quick={"seeds": 2, "episodes": 2, "values": 2},
)
