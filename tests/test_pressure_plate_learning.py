"""The task factor on the pressure plate: its view of the graph, the training env, a trained model as a policy."""

from __future__ import annotations

import pytest
import torch
from wtfg.tasks.pressure_plate.env import PressurePlateConfig
from wtfg.tasks.pressure_plate.modulated import PressurePlateModulatorEnv, modulator

from wtfg.checkpoint import save_checkpoint
from wtfg.modulator import Decision


def test_following_the_oracle_through_the_modulator_env_solves_the_puzzle():
    env = PressurePlateModulatorEnv(robots=(2,))
    inp = env.reset(4)
    assert inp.paths.shape[:3] == (1, 2, 4) and sorted(inp.robots[0, :, 0].tolist()) == [0.25, 0.75]
    done, info = False, {}
    while not done:
        label = env.expert()
        n = len(label)
        d = Decision(action=torch.zeros(1, n, 2), log_prob=torch.zeros(1, n), entropy=torch.zeros(1, n),
                     selection=label.view(1, n), gain=torch.full((1, n), 20.0))
        inp, reward, done, info = env.step(d)
        assert reward.shape == (n,) and bool((reward == reward[0]).all())  # the team reward for every robot
    assert info["stage"] == 3, info


def test_a_trained_model_runs_as_a_pressure_plate_policy(tmp_path):
    from wtfg.tasks.pressure_plate.experiment import run_episode
    from wtfg.tasks.pressure_plate.policies import PolicyConfig

    torch.manual_seed(0)
    state = {"task": "pressure-plate", "method": "ld", "spec": {"kind": "modulator"},
             "state_dict": modulator().state_dict()}
    path = save_checkpoint(tmp_path / "model.pt", state)
    trace = run_episode("ld", 1, PressurePlateConfig(robots=3, max_steps=30), policy=PolicyConfig(checkpoint=str(path)))
    assert trace.metrics.steps == 30 and any(c is not None for step in trace.choices for c in step)
    with pytest.raises(ValueError, match="no trained 'rl' model|not a pressure-plate"):
        run_episode("rl", 1, PressurePlateConfig(robots=2, max_steps=5),
                    policy=PolicyConfig(checkpoint=str(tmp_path / "missing.pt")))
