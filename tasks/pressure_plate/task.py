"""Task 3, the multi-robot pressure-plate puzzle, as a :class:`wtfg.task.Task` (paper appendix D.3).

Policies: steepest-path AICON, the appendix E.3 expert and the KNN baseline (fitted on the
expert's labelled steps: ``--knn-demos`` or ``--knn-episodes`` fresh expert episodes of the same
options, seeds 10⁶ + k), and the shipped task factors ``rl`` and ``ld``; the end-to-end baselines
whose model is shipped (on :class:`~wtfg.tasks.pressure_plate.training.PressurePlateDirectEnv`, up
to 6 robots). Main metric: ``stage_fraction``. Sweeps (paper fig. 3d-e): the number of ground
robots (generalisation; the paper trained on 2-4) and static obstacles never seen in training (OOD).
"""

from __future__ import annotations

from pathlib import Path

from wtfg.tasks.pressure_plate.config import GraphConfig, PolicyConfig, PressurePlateConfig

from wtfg.task import Demonstrations, Sweep, Task, lazy

POLICIES = ("aicon", "expert", "knn", "rl", "ld")
END_TO_END = ("mlp", "rnn", "mamba", "transformer")
DEMO_FIELDS = {
    "episode": "episode index",
    "step": "step within the episode",
    "robot": "ground robot index",
    "label": "the target the expert assigns (index into targets)",
    "path": "index of the labelled goal's steepest path among result.paths.for_action(robot action) (-1: none)",
    "features": "(12,) the KNN features: x, y, plate_left_x, plate_left_y, plate_right_x, plate_right_y, goal_x, "
    "goal_y, door_open, teammates_left, left_plate_margin, right_plate_margin",
    "gradients": "(4, 2) ∇_a g_k of the robot's four goals into its action (0 where unavailable)",
    "available": "(4,) whether each of the robot's goals is available",
    "stage": "the true stage of the episode at that step",
}
"""What ``wtfg demos pressure-plate`` records per step and ground robot: the E.3 expert's label with the
KNN features (:data:`wtfg.tasks.pressure_plate.knn.FEATURES`) and appendix B's gradient features."""


TASK = Task(
    name="pressure-plate",
    summary="pressure-plate puzzle: ground robots hold plates to open a door (paper task 3)",
    description="Ground robots in the left room must all reach the goal in the right room; the door between "
    "is open only while some robot stands on a pressure plate, and a quadrotor charts the plates (pymunk, "
    "PettingZoo). Policies: AICON (steepest path), the appendix E.3 expert, the KNN baseline (trained on "
    "--knn-demos or on --knn-episodes fresh expert episodes) and the shipped task factors (rl, ld). Writes "
    "summary.json (per-episode stage fraction, success, stage, length, return), one MCAP log per episode and "
    "episode.png (time-coloured trajectories, the stage machine and the door over time).",
    configs={"env": PressurePlateConfig, "graph": GraphConfig, "policy": PolicyConfig},
    episodes=lazy("wtfg.tasks.pressure_plate.episodes:PressurePlateEpisodes"),
    policies=POLICIES,
    learned=("rl", "ld"),
    metric="stage_fraction",
    metric_help="stages completed of 3, 1 for a success",
    sweeps=(Sweep("robots", (2, 3, 4, 5, 6), "generalisation", training=(2, 4), label="number of ground robots",
                  option="env.robots"),
            Sweep("obstacles", (0, 2, 4), "ood", label="number of static obstacles", option="env.obstacles")),
    quick={"seeds": 2, "episodes": 1, "values": 2},
    end_to_end=END_TO_END,
    training=lazy("wtfg.tasks.pressure_plate.training:TRAINING"),
    demos=Demonstrations(policy="expert", fields=DEMO_FIELDS, expert="appendix E.3 assignment rules", episodes=10,
                         seed=10**6),
    evidence=lazy("wtfg.tasks.pressure_plate.evidence:pressure_plate_dataset"),
    models=Path(__file__).parent / "models",
    replay_graph=lazy("wtfg.tasks.pressure_plate.episodes:graph_from_metadata"),
    smoke={"env": {"robots": 2, "max_steps": 30}, "policy": {"knn_episodes": 1}},
)
