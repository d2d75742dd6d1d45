"""The pressure plate for ``wtfg train pressure-plate`` (registered in :data:`wtfg.learning.TRAINABLE`).

``rl`` / ``ld``: :class:`~wtfg.tasks.pressure_plate.modulated.PressurePlateModulatorEnv` (N ∈ {2, 3, 4}
robots per episode, the E.3 oracle for the LD bonus) with the pressure-plate modulator. The
end-to-end baselines' flat-observation view of this task is not written yet.
"""

from __future__ import annotations

from wtfg.tasks.pressure_plate.modulated import (
                                                 CONTEXT_FEATURES,
                                                 PATH_FEATURES,
                                                 ROBOT_FEATURES,
                                                 PressurePlateModulatorEnv,
                                                 modulator,
)

from wtfg.learning import TaskTraining
from wtfg.ppo import CentralCritic, PPOConfig

TRAINING = TaskTraining(
    name="pressure-plate",
    modulator_env=PressurePlateModulatorEnv,
    modulator=modulator,
    critic=lambda: CentralCritic(ROBOT_FEATURES, CONTEXT_FEATURES, PATH_FEATURES),
    ppo=PPOConfig(frames_per_batch=800, minibatch=200),
    iterations={"default": 10},
    unavailable={m: "the end-to-end baselines' flat-observation env of the pressure plate is not written yet"
                 for m in ("mlp", "rnn", "mamba", "transformer")},
)
