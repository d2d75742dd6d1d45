"""Handover policies that need no learning: steepest-path AICON and the scripted expert.

Both are action rules of :func:`wtfg.loop.run` (``(graph, result, previous) -> actions``, with a
``reset(frame)`` the loop calls at each episode's start) and keep a per-step record (``records``)
of the candidates they saw and what they chose, which the episode's choice counts and
``wtfg demos handover`` read.

* :class:`AiconPolicy`: per arm, the steepest valid real path (paper eq. ``aicon_og`` on the gated
  gradients), executed by the :class:`HandoverController`; nullspace candidates are never chosen.
* :class:`ExpertPolicy`: the :class:`ScriptedExpert`'s displacement and grip commands on the true
  state, each arm's displacement explained by an NNLS soft label over its candidates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from wtfg.tasks.handover.candidates import arm_candidates, soft_label
from wtfg.tasks.handover.controller import ControllerConfig, HandoverController
from wtfg.tasks.handover.expert import ScriptedExpert
from wtfg.tasks.handover.graph import name
from wtfg.tasks.handover.layout import ARMS


@dataclass
class StepRecord:
    """What a policy saw and did at one step (per arm: candidates, choice, label)."""

    step: int
    candidates: dict = field(default_factory=dict)
    choice: dict = field(default_factory=dict)
    labels: dict = field(default_factory=dict)
    commands: dict = field(default_factory=dict)


class AiconPolicy:
    """AICON's steepest path per arm through the handover controller."""

    def __init__(self, controller: ControllerConfig | None = None):
        self.controller = HandoverController(controller or ControllerConfig())
        self.records: list[StepRecord] = []

    def reset(self, frame=None) -> None:
        """Start an episode (``frame``: its first frame, unused)."""
        self.controller.reset()
        self.records = []

    def __call__(self, graph, result, previous):
        rec = StepRecord(result.step)
        out = {}
        for arm in ARMS:
            cand = arm_candidates(result, arm)
            out[name("disp", arm)] = self.controller.displacement(cand, cand.steepest)
            out[name("grip", arm)] = self.controller.grip(result, arm)
            rec.candidates[arm], rec.choice[arm] = cand, cand.steepest
            rec.commands[arm] = out[name("disp", arm)].numpy()
        self.records.append(rec)
        return out


class ExpertPolicy:
    """The scripted expert as an action rule, labelling each arm's command with its soft label.

    Args:
        driver: the :class:`HandoverDriver` whose latest observation the expert reads (and whose
            scenario and seed start each episode).
        seed: seeds the expert's handover point until the first reset.
    """

    def __init__(self, driver, seed: int = 0):
        self.driver = driver
        self.expert = ScriptedExpert(seed)
        self.records: list[StepRecord] = []

    def reset(self, frame=None) -> None:
        """Start an episode: the driver's scenario, the expert's handover point drawn from the driver's seed."""
        self.expert.reset(self.driver.info["scenario"], self.driver.seed)
        self.records = []

    def __call__(self, graph, result, previous):
        a = self.expert.act(self.driver.obs)
        rec = StepRecord(result.step)
        out = {}
        for i, arm in enumerate(ARMS):
            disp = torch.as_tensor(a[4 * i: 4 * i + 3], dtype=torch.float64)
            out[name("disp", arm)] = disp
            out[name("grip", arm)] = torch.as_tensor(a[4 * i + 3: 4 * i + 4], dtype=torch.float64)
            cand = arm_candidates(result, arm)
            rec.candidates[arm] = cand
            rec.labels[arm] = soft_label(cand, disp.numpy())
            rec.commands[arm] = np.asarray(disp)
        self.records.append(rec)
        return out
