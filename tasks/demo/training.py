"""The demo's training (``wtfg train demo``): small enough to train in seconds, a check of the pipeline.

The task factor sees the demo's two gradient paths to the velocity (``reach → robot`` and
``reach → target → robot``) and chooses one per step with a gain; the end-to-end baselines see
the raw sensor readings and command the velocity directly. Rewards: −0.1 per step, +10 when the
target is reached (episode over), at most ``STEPS`` steps. The expert oracle labels the steepest
path (for the demo, AICON is the expert).
"""

from __future__ import annotations

import numpy as np
import torch

from wtfg.learning import TaskTraining
from wtfg.modulator import Decision, ModulatorInput, PathModulator
from wtfg.ppo import CentralCritic, PPOConfig
from wtfg.rules import selector_step, steepest

STEPS = 200
GAIN = 60.0  # κ_base: the demo's gain


def _config(seed: int):
    from wtfg.tasks.demo.point_robot import DemoConfig

    return DemoConfig(steps=STEPS, seed=seed, gain=GAIN)


def _reward(world, config) -> tuple[float, bool]:
    hit = float(np.hypot(*(world.target - world.robot))) < config.reach_radius
    return (10.0 if hit else -0.1), hit or world.done


class DemoModulatorEnv:
    """The demo behind the task factor's interface (one robot, two paths)."""

    def reset(self, seed: int) -> ModulatorInput:
        from wtfg.tasks.demo.point_robot import PointRobotWorld, build_graph

        self.config = _config(seed)
        self.world = PointRobotWorld(self.config)
        self.graph = build_graph(self.config).build()
        self.graph.reset()
        self.velocity = np.zeros(2)
        return self._observe(self.world.reset(seed))

    def _observe(self, frame) -> ModulatorInput:
        self.result = self.graph.step(frame.measurements, frame.actions)
        self.paths = self.result.paths.for_action("velocity")
        b = self.result.beliefs
        robot = torch.tensor([[[0.5, *b["robot"].mean.tolist(), *self.velocity]]], dtype=torch.float32)
        context = torch.tensor([[*b["target"].mean.tolist(), float(b["target"].cov.trace())]], dtype=torch.float32)
        g = self.paths.gradients.to(torch.float32)
        return ModulatorInput(robot, context, g[None, None, :, :2], torch.ones(1, 1, dtype=torch.bool),
                              self.paths.available.view(1, 1, -1).clone())

    def expert(self) -> torch.Tensor:
        i = steepest(self.paths)
        return torch.tensor([-1 if i is None else i])

    def step(self, decision: Decision):
        index, gain = int(decision.selection[0, 0]), float(decision.gain[0, 0].detach())
        step = selector_step(self.paths, index, gain) if index >= 0 else torch.zeros(2, dtype=torch.float64)
        self.velocity = np.clip(-step.numpy(), -1.0, 1.0)
        frame = self.world.step({"velocity": self.velocity})
        reward, done = _reward(self.world, self.config)
        reached = reward > 0
        return self._observe(frame), torch.tensor([reward]), reached, done and not reached, {}


class DemoDirectEnv:
    """The demo for the end-to-end baselines: raw readings in, velocity out.

    Observation: the position reading (2), the latest range–bearing reading (2) and the steps
    since it arrived (1).
    """

    def reset(self, seed=None):
        from wtfg.tasks.demo.point_robot import PointRobotWorld

        self.config = _config(0 if seed is None else seed)
        self.world = PointRobotWorld(self.config)
        self.sighting, self.age = np.zeros(2), 0.0
        return self._observe(self.world.reset(seed)), {}

    def _observe(self, frame) -> np.ndarray:
        if "target_range_bearing" in frame.measurements:
            self.sighting, self.age = np.asarray(frame.measurements["target_range_bearing"]), 0.0
        else:
            self.age += 1.0
        return np.concatenate([frame.measurements["robot_position"], self.sighting, [self.age / 10.0]])

    def step(self, action):
        frame = self.world.step({"velocity": np.clip(np.asarray(action, dtype=float), -1.0, 1.0)})
        reward, done = _reward(self.world, self.config)
        hit = reward > 0
        return self._observe(frame), reward, hit, done and not hit, {}


TRAINING = TaskTraining(
    name="demo",
    modulator_env=DemoModulatorEnv,
    modulator=lambda: PathModulator(5, 3, 2, kappa_base=GAIN),
    critic=lambda: CentralCritic(5, 3, 2),
    direct_env=DemoDirectEnv,
    direct_dims=(5, 2),
    ppo=PPOConfig(frames_per_batch=400, minibatch=200, lr_policy=1e-3, lr_critic=1e-3),
    iterations={"default": 10},
)
