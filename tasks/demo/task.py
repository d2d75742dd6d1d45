"""The point-robot demo as a :class:`wtfg.task.Task`: small, fast, and a check of the machinery.

Policies: AICON's steepest rule at the demo's gain (``aicon``) and at a third of it
(``aicon-slow``). Metrics: ``success`` (the target reached within the step budget),
``efficiency`` (the fraction of the budget left when it was reached, 0 if never), ``steps``,
final distance and target-estimate error. Sweeps: the sighting period (generalisation; the
demo's default of 4 is the "training" value) and the range noise (out of distribution).
Training: :mod:`wtfg.tasks.demo.training` (the task factor over the demo's two paths, and the
end-to-end baselines on the raw readings).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from wtfg.task import Episodes, Sweep, Task
from wtfg.tasks.demo.point_robot import DemoConfig

GAINS = {"aicon": 60.0, "aicon-slow": 20.0}
STEPS = 200
"""The step budget of the demo's evaluation episodes."""


class DemoEpisodes(Episodes):
    """The demo's hooks: one point-robot world, one graph, AICON's steepest rule at a gain."""

    def __init__(self, configs):
        super().__init__(configs)
        self.config: DemoConfig = self.configs["demo"]
        self.horizon = self.config.steps
        self.dt = self.config.dt
        self._driver = self._graph = None

    @property
    def driver(self):
        from wtfg.tasks.demo.point_robot import PointRobotWorld

        if self._driver is None:
            self._driver = PointRobotWorld(self.config)
        return self._driver

    def graph(self, seed):
        from wtfg.tasks.demo.point_robot import build_graph

        if self._graph is None:
            self._graph = build_graph(self.config).build()
        return self._graph

    def policy(self, name, checkpoint=None):
        from wtfg.rules import Steepest

        if name not in GAINS:
            raise ValueError(f"the demo has no policy {name!r}; choose one of {', '.join(GAINS)}")
        return Steepest(GAINS[name] * self.config.gain / GAINS["aicon"])

    def _distance(self, frame) -> float:
        gt = frame.ground_truth
        return float(np.hypot(*(gt["target"] - gt["robot"])))

    def stop(self, frame, result):
        return self.config.stop_on_reach and self._distance(frame) < self.config.reach_radius

    def metrics(self, rollout):
        last, belief = rollout.frames[-1], rollout.results[-1].beliefs
        hit = self._distance(last) < self.config.reach_radius
        return {"success": float(hit), "efficiency": (1.0 - rollout.steps / self.horizon) if hit else 0.0,
                "steps": float(rollout.steps), "final_distance": self._distance(last),
                "target_error": float(np.hypot(*(belief["target"].mean.numpy() - last.ground_truth["target"])))}

    def direct_env(self):
        from wtfg.tasks.demo.training import DemoDirectEnv

        return DemoDirectEnv()

    def direct_metrics(self, info):
        return {k: float(v) for k, v in info.items()}


def _condition(configs, condition, value):
    demo = configs["demo"]
    if condition == "sighting_every":
        demo = dataclasses.replace(demo, sighting_every=int(value))
    elif condition == "range_std":
        demo = dataclasses.replace(demo, range_std=float(value))
    return {**configs, "demo": demo}


def _training():
    from wtfg.tasks.demo.training import TRAINING

    return TRAINING


def _replay_graph(metadata):
    from wtfg.tasks.demo.point_robot import graph_from_metadata

    return graph_from_metadata(metadata)


@dataclasses.dataclass(frozen=True)
class EvalDemoConfig(DemoConfig):
    """The demo world as its evaluation plays it: 200 steps, ended when the target is reached."""

    steps: int = dataclasses.field(default=STEPS, metadata={"help": "step budget at 20 Hz"})
    stop_on_reach: bool = dataclasses.field(default=True, metadata={
        "help": "end the episode as soon as the target is reached"})


TASK = Task(
    name="demo",
    summary="a point robot reaches a target it sees through range and bearing (the set-up's check)",
    description="A 2-D point robot with a noisy position sensor reaches a target seen through a noisy "
    "range-bearing sensor every 4th step, driven by AICON's steepest gradient path.",
    configs={"demo": EvalDemoConfig},
    episodes=DemoEpisodes,
    policies=tuple(GAINS),
    metric="efficiency",
    sweeps=(Sweep("sighting_every", (1, 2, 4, 8, 16), "generalisation", training=(4, 4),
                  label="range-bearing sensor period [steps]"),
            Sweep("range_std", (0.02, 0.1, 0.3), "ood", label="range noise [m]")),
    condition=_condition,
    quick={"seeds": 2, "episodes": 2, "values": 2},
    training=_training,
    models=Path(__file__).parent / "models",
    replay_graph=_replay_graph,
    smoke={"demo": {"steps": 40}},
)
