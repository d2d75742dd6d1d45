"""The pressure-plate policies that need no reinforcement learning: AICON, the expert, KNN.

Every policy is a :data:`wtfg.loop.ActionRule`: it maps a step of the AICON graph to one velocity
per robot (:meth:`PressurePlatePolicy.command`) and keeps the goal each robot followed, step by
step, in ``choices`` (the episode's trace). A robot *follows a goal*
by descending that goal's gradient into its action (the sum of the goal's paths),
``v = clip(-w ∇_a g)``, clipped in norm to its speed; the quadrotor follows the map goal in all
of them except AICON, where every action takes its own steepest path.

* :class:`Aicon` — AICON's base rule (eq. ``aicon_og``): each action follows its steepest path.
* :class:`Expert` — each ground robot follows the goal the E.3 oracle assigns it
  (:mod:`wtfg.tasks.pressure_plate.expert`).
* :class:`Knn` — each ground robot follows the goal a k-nearest-neighbours classifier trained
  on expert-labelled steps predicts (:mod:`wtfg.tasks.pressure_plate.knn`).

Obstacles' keep-clear goals are added to every ground robot's command by all three.
"""

from __future__ import annotations

import torch
from wtfg.tasks.planar.control import clip_norm
from wtfg.tasks.pressure_plate.config import PolicyConfig, PressurePlateConfig  # noqa: F401  (PolicyConfig re-exported)
from wtfg.tasks.pressure_plate.expert import PressurePlateExpert
from wtfg.tasks.pressure_plate.graph import PressurePlateNames
from wtfg.tasks.pressure_plate.knn import KnnClassifier, robot_features

from wtfg.graph import StepResult
from wtfg.rules import steepest


class PressurePlatePolicy:
    """Base: the names, speeds and gains, and the command helpers.

    Subclasses implement :meth:`choose`, the target index per robot (or override :meth:`command`).
    ``choice`` holds the goal each robot followed in the last step (``None``: none), ``choices``
    one copy of it per step of the episode.
    """

    name = "base"

    def __init__(self, names: PressurePlateNames, env: PressurePlateConfig, config: PolicyConfig | None = None):
        self.names, self.env, self.config = names, env, config or PolicyConfig()
        self.choice: list[str | None] = [None] * len(names.robots)
        self.choices: list[list[str | None]] = []

    def reset(self, frame=None) -> None:
        """Start an episode (``frame``: its first frame, unused)."""
        self.choice, self.choices = [None] * len(self.names.robots), []

    def __call__(self, graph, result: StepResult, previous=None) -> dict[str, torch.Tensor]:
        """The velocities (a :data:`wtfg.loop.ActionRule`); the step's choice is kept in :attr:`choices`."""
        out = self.command(result)
        self.choices.append(list(self.choice))
        return out

    def follow(self, result: StepResult, goal: str, action: str, gain: float) -> torch.Tensor:
        """``-w ∇_a g`` for ``goal`` (zero where it is unavailable)."""
        if not result.goal_available[goal]:
            return torch.zeros(2, dtype=torch.float64)
        return -gain * result.paths.goal_total(goal, action)

    def clearance(self, result: StepResult, i: int) -> torch.Tensor:
        """The sum of robot ``i``'s keep-clear commands."""
        v = torch.zeros(2, dtype=torch.float64)
        for g in self.names.clearance_goals[i]:
            v = v + self.follow(result, g, self.names.actions[i], self.config.clearance_gain)
        return v

    def choose(self, result: StepResult) -> list[int]:
        """The target index (into :data:`wtfg.tasks.pressure_plate.graph.TARGETS`) per robot."""
        raise NotImplementedError

    def command(self, result: StepResult) -> dict[str, torch.Tensor]:
        """This step's velocities by action name (sets :attr:`choice`)."""
        n, c = self.names, self.config
        out = {n.drone_action: clip_norm(self.follow(result, n.map_goal, n.drone_action, c.drone_gain),
                                         self.env.drone_speed)}
        for i, k in enumerate(self.choose(result)):
            goal = n.goals[i][k]
            self.choice[i] = goal
            v = self.follow(result, goal, n.actions[i], c.ground_gain) + self.clearance(result, i)
            out[n.actions[i]] = clip_norm(v, self.env.ground_speed)
        return out


class Aicon(PressurePlatePolicy):
    """AICON's steepest path per action (``a = -w ∇^{p*}``, ``p* = argmax ‖∇^p‖`` over available paths)."""

    name = "aicon"

    def command(self, result):
        n, c = self.names, self.config
        out = {}
        rows = [(n.drone_action, c.drone_gain, self.env.drone_speed, None)]
        rows += [(a, c.ground_gain, self.env.ground_speed, i) for i, a in enumerate(n.actions)]
        for action, gain, speed, i in rows:
            paths = result.paths.for_action(action)
            k = steepest(paths)
            step = torch.zeros(2, dtype=torch.float64) if k is None else paths.gradients[k]
            v = -gain * step
            if i is not None:
                self.choice[i] = None if k is None else paths.paths[k].goal
                v = v + self.clearance(result, i)
            out[action] = clip_norm(v, speed)
        return out


class Expert(PressurePlatePolicy):
    """Each ground robot follows the goal the E.3 oracle assigns it."""

    name = "expert"

    def __init__(self, names, env, config=None):
        super().__init__(names, env, config)
        self.oracle = PressurePlateExpert(names, env.plate_radius)

    def choose(self, result):
        return [int(k) for k in self.oracle.labels(result)]


class Knn(PressurePlatePolicy):
    """Each ground robot follows the goal a KNN classifier (trained on expert-labelled steps) predicts.

    Args:
        classifier: a fitted :class:`KnnClassifier` over :func:`robot_features`.
    """

    name = "knn"

    def __init__(self, names, env, config=None, classifier: KnnClassifier | None = None):
        super().__init__(names, env, config)
        if classifier is None or classifier.X is None:
            raise ValueError("the KNN policy needs a fitted KnnClassifier (wtfg.tasks.pressure_plate.knn.fit_knn)")
        self.classifier = classifier

    def choose(self, result):
        return [int(k) for k in self.classifier.predict(robot_features(result, self.names))]


POLICIES = {p.name: p for p in (Aicon, Expert, Knn)}
"""The policies that need no reinforcement learning, by their command-line name."""

LEARNED = ("rl", "ld")
"""The learned task factors (trained by ``wtfg train pressure-plate``; the shipped models by default)."""


def make_policy(name: str, names: PressurePlateNames, env: PressurePlateConfig, config: PolicyConfig | None = None,
                classifier: KnnClassifier | None = None, *, checkpoint=None) -> PressurePlatePolicy:
    """The policy called ``name`` (:data:`POLICIES` or :data:`LEARNED`); ``knn`` needs a fitted ``classifier``.

    ``checkpoint``: a trained task factor's ``model.pt`` for ``rl``/``ld`` (default: the shipped one).
    """
    if name in LEARNED:
        from wtfg.tasks.pressure_plate.modulated import Modulated, modulator

        from wtfg.models import load_policy

        config = config or PolicyConfig()
        policy = load_policy(lambda: modulator(config.ground_gain), "pressure-plate", name, checkpoint or None)
        rule = Modulated(names, env, config, policy=policy)
        rule.name = name  # the figure's title names the method (rl, ld)
        return rule
    if name not in POLICIES:
        raise ValueError(f"unknown pressure-plate policy '{name}': choose one of {sorted(POLICIES) + list(LEARNED)}")
    if name == "knn":
        return Knn(names, env, config, classifier)
    return POLICIES[name](names, env, config)
