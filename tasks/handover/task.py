"""The bimanual handover as a :class:`wtfg.task.Task` (``wtfg run/demos/train/eval/evidence handover``).

Light by design (no robosuite, MuJoCo or Gymnasium at import): the episodes are
:class:`~wtfg.tasks.handover.episodes.HandoverEpisodes`, built when the task runs.

Methods: steepest-path AICON, the scripted expert, the shipped LD and RL selectors and the end-to-end
baselines (on :class:`~wtfg.tasks.handover.direct.HandoverDirectEnv`) whose model is shipped in
``tasks/handover/models/``. Metrics: ``success`` (the main one), ``steps``, ``giver_grasped``, the
receiver's final distance to its grasp point. Sweeps (paper fig. 3d–e, table
``tab:handover_eval_conditions``): the number of box obstacles (generalisation; training used one)
and each out-of-distribution condition. Demonstrations: the scripted expert with NNLS soft labels
over the seven candidates (:data:`~wtfg.tasks.handover.episodes.DEMO_FIELDS`).
"""

from __future__ import annotations

from pathlib import Path

from wtfg.tasks.handover.conditions import CONDITIONS
from wtfg.tasks.handover.config import EnvConfig

from wtfg.task import IN_DISTRIBUTION, Demonstrations, Sweep, Task, lazy

POLICIES = ("aicon", "expert", "ld", "rl")
END_TO_END = ("mlp", "rnn", "mamba", "transformer")
""":data:`wtfg.end_to_end.KINDS` (not imported: it needs torch)."""
DEMO_FIELDS = {
    "episode": "episode index (its seed is --seed + episode)",
    "step": "control step of the row",
    "arm": "0 giver, 1 receiver",
    "success": "whether the episode succeeded",
    "directions": "(N, 7, 3) the arm's seven candidate directions",
    "valid": "(N, 7) their validity mask",
    "features": "(N, 31) the candidate features (Candidates.features: directions, validity mask, the real "
                "paths' gated gradient norms)",
    "context": "(N, 14) own and teammate end-effector, object, own grasp, reach, obstacle distance and "
               "proximity estimates, and the arm id",
    "command": "(N, 3) the expert's displacement command",
    "weights": "(N, 7) the NNLS weights of the candidates that explain the command's direction",
    "label": "(N, 7) the soft label of the demonstrated direction (the weights normalised)",
    "residual": "(N,) the NNLS residual of the unit command direction",
}
"""What ``wtfg demos handover`` stores: one row per (episode, step, arm) where the expert moved the arm."""


def _replay_graph(metadata):
    """The graph of a handover run log: the object kind of the scenario its seed drew under its config."""
    import json

    from wtfg.tasks.handover.episodes import object_kind
    from wtfg.tasks.handover.graph import build_graph

    if "config" in metadata:  # wtfg run's logs: {"env": {...}}
        env = json.loads(metadata["config"])["env"]
    elif "env" in metadata:  # the logs of the handover's own runner before it
        env = json.loads(metadata["env"])
    else:
        raise ValueError("this handover log's metadata has no environment config ('config' or 'env')")
    if "seed" not in metadata:
        raise ValueError("this handover log's metadata has no 'seed' (the scenario, and so the object, depends on it)")
    return build_graph(object_kind=object_kind(EnvConfig(**env), int(metadata["seed"])))


TASK = Task(
    name="handover",
    summary="bimanual handover over box obstacles (two Pandas, robosuite)",
    description="Two opposed Franka Pandas hand an object over a box obstacle. Runs seeded episodes of "
    "steepest-path AICON, the scripted expert or the learned LD and RL selectors through the handover AICON "
    "graph; writes summary.json, one MCAP log per episode and the path plots of the first three episodes "
    "(and snapshots with --render-offscreen).",
    configs={"env": EnvConfig},
    episodes=lazy("wtfg.tasks.handover.episodes:HandoverEpisodes"),
    policies=POLICIES,
    learned=("ld", "rl"),
    metric="success",
    metric_help="share of episodes whose object was handed over",
    sweeps=(Sweep("obstacles", (1, 2, 3, 4), "generalisation", training=(1, 1), label="number of box obstacles",
                  option="env.obstacles"),
            Sweep("ood", tuple(c for c in CONDITIONS if c != IN_DISTRIBUTION), "ood",
                  label="out-of-distribution condition", option="env.condition")),
    quick={"seeds": 2, "episodes": 1, "values": 2},
    end_to_end=END_TO_END,
    training=lazy("wtfg.tasks.handover.training:TRAINING"),
    demos=Demonstrations(policy="expert", fields=DEMO_FIELDS, episodes=10,
                         expert="the scripted expert on the true state, with NNLS soft labels over the seven "
                         "candidates"),
    evidence=lazy("wtfg.tasks.handover.evidence:handover_dataset"),
    models=Path(__file__).parent / "models",
    replay_graph=_replay_graph,
    smoke={"env": {"horizon": 25}},
)
