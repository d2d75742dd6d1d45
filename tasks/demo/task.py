"""The point-robot demo as a :class:`wtfg.task.Task`: small, fast, and a check of the machinery.

It adds the command ``wtfg demo`` (the set-up's main job: one logged, plotted run of AICON).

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
from wtfg.tasks.demo.point_robot import DemoConfig

from wtfg.task import Episodes, Sweep, Task, lazy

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


def _demo_command(args) -> int:
    from wtfg.tasks.demo.point_robot import run_demo

    from wtfg.cli.options import config_from_args


    config = config_from_args(DemoConfig, args)
    s = run_demo(config, Path(args.out), progress=not args.quiet)
    reached = f"reached at step {s.reached_at}" if s.reached_at is not None else "NOT reached"
    print(f"wtfg demo: point robot → target, {s.steps} steps at {1 / config.dt:.0f} Hz, target {reached}")
    print(f"  final distance robot–target (true): {s.final_distance:.4f} m")
    print(f"  final error of the target estimate:  {s.target_error:.4f} m")
    print(f"  final error of the robot estimate:   {s.robot_error:.4f} m")
    print(f"  control steps/s (median step, GTSAM + gradient paths + rule): {s.steps_per_second:.0f}")
    print(f"  log:  {s.log}  (MCAP, opens in Foxglove; `wtfg replay {s.log}` re-runs its estimation)")
    print(f"  plot: {s.plot}")
    return 0 if s.reached_at is not None else 1


def _add_demo_command(sub) -> None:
    from wtfg.cli.options import add_config_arguments, add_output_arguments

    demo = sub.add_parser(
        "demo", help="run a small self-contained AICON graph (point robot reaches a target)",
        description="A 2-D point robot with a noisy position sensor reaches a target it sees through a noisy "
        "range-bearing sensor, driven by AICON's steepest gradient path. Writes an MCAP log and a PNG plot. "
        "(The same world is the task `demo` of `wtfg run/eval/train`.)",
    )
    add_config_arguments(demo, DemoConfig)
    add_output_arguments(demo, "runs/demo")
    demo.set_defaults(func=_demo_command)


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
    metric_help="share of the step budget left at the target, 0 if missed",
    sweeps=(Sweep("sighting_every", (1, 2, 4, 8, 16), "generalisation", training=(4, 4),
                  label="range-bearing sensor period [steps]", option="demo.sighting_every"),
            Sweep("range_std", (0.02, 0.1, 0.3), "ood", label="range noise [m]", option="demo.range_std")),
    quick={"seeds": 2, "episodes": 2, "values": 2},
    training=lazy("wtfg.tasks.demo.training:TRAINING"),
    models=Path(__file__).parent / "models",
    replay_graph=lazy("wtfg.tasks.demo.point_robot:graph_from_metadata"),
    commands=_add_demo_command,
    smoke={"demo": {"steps": 40}},
)
