"""The handover's evidence reader (``wtfg evidence handover``).

``handover`` (``wtfg demos handover``): one row per step and arm where the expert moved the arm
  and the seven candidates explain its direction (soft label summing to one); the choice is the
  **argmax of the NNLS soft label** (the categorical likelihood takes hard choices; the LD selector
  trains by cross-entropy on the soft label itself, so the hard choice discards the label's
  spread); the gradients ``(7, 3)`` are the gated real path gradients ``∇^p`` for the reach,
  carry and avoid candidates and zero for the four nullspace directions (the directional
  derivative of the steepest cost along them is zero by construction, so AICON's steepest rule
  never picks them), available where the candidate is valid. The task context is what the LD
  selector reads (:func:`wtfg.tasks.handover.learned.demo_arrays`): the candidate features
  (directions, validity mask, real gradient norms) and the graph-state context; the raw
  observation the graph-state context vector alone (end-effectors, object, grasp, reach, obstacle
  distance and proximity, arm id: the state an end-to-end policy reads, without the gradients).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from wtfg.evidence.dataset import DatasetError, PolicyDataset
from wtfg.evidence.decisions import Decisions, SampledBehaviour
from wtfg.evidence.tasks import load_demos, select_rows, selector_dataset


def handover_dataset(data: str | Path, max_rows: int | None = None) -> PolicyDataset:
    """The handover expert's candidate choices in ``data/demos.npz`` (``wtfg demos handover``; see the module
    docstring: the choice is the argmax of the soft label)."""
    path, d = load_demos(data, "handover", ("directions", "valid", "features", "context", "label"))
    label, valid, directions = d["label"], d["valid"].astype(bool), d["directions"]
    n_real = 3
    if directions.ndim != 3 or directions.shape[2] != 3 or not label.shape == valid.shape == directions.shape[:2]:
        raise ValueError(f"{path}: expected directions (M, 7, 3) with valid and label (M, 7), got "
                         f"{directions.shape}, {valid.shape}, {label.shape}")
    keep = select_rows((label.sum(axis=1) > 0.5) & valid.any(axis=1), max_rows, path,
                 "row whose demonstrated direction the candidates explain (soft label summing to one)")
    choices = np.where(valid, label, -1.0).argmax(axis=1)
    norms = d["features"][:, -n_real:]  # Candidates.features() ends with the real paths' gated gradient norms
    magnitude = np.concatenate([norms, np.zeros((len(norms), directions.shape[1] - n_real))], axis=1)
    gradients = -directions * magnitude[:, :, None]  # directions are the unit descent directions -∇/‖∇‖
    context = np.concatenate([d["features"], d["context"]], axis=1)
    return selector_dataset(context[keep], choices[keep], gradients[keep], valid[keep], d["context"][keep])


DECISION_FIELDS = ("features", "mask", "gradients", "raw", "choices", "episode", "step", "arm")
"""What :class:`HandoverDecisions` holds per row (one arm at one step)."""


class HandoverDecisions(Decisions):
    """The handover's decisions recorded through its graph (:func:`record_handover_decisions`), per (step, arm):

    * ``features`` ``(55,)``/``mask`` ``(8,)`` — the LD selector's input (:func:`~.learned.arm_inputs`: the
      candidate features and the arm's graph-state context; the seven candidates' validity and "stay");
    * ``gradients`` ``(8, 3)`` — the gated real path gradients for reach, carry and avoid, zero for the four
      nullspace directions and "stay" (what structure-only reads through ``β‖∇ᵖ‖``);
    * ``raw`` — the last ``window`` flat env observations (:meth:`~.direct.HandoverDirectEnv.flatten`, what
      the end-to-end baselines read), oldest first, zeros before the episode's first;
    * ``choices`` — the candidate the policy chose, :data:`~.learned.STAY` for "stay";
    * ``episode``, ``step``, ``arm``.
    """

    fields = DECISION_FIELDS

    def dataset(self) -> PolicyDataset:
        """The rows as a :class:`PolicyDataset`: ``inputs`` the selector's (as it read them), ``raw`` standardised
        per feature, ``context`` the standardised features (the reference classes'), gradients by their median
        norm."""
        from wtfg.evidence.tasks import standardise, unit_median_norm

        a, n = self.arrays, len(self)
        if n == 0:
            raise DatasetError("no handover decisions recorded: play more (or longer) episodes")
        available = a["mask"].astype(bool)
        t = lambda x: torch.as_tensor(np.asarray(x))  # noqa: E731
        return PolicyDataset(context=t(standardise(a["features"])), choices=t(a["choices"]).long(),
                             gradients=t(unit_median_norm(a["gradients"].astype(float), available)),
                             available=t(available), raw=t(self.standardised_raw()),
                             inputs={"features": t(a["features"]).double(), "mask": t(available)})


class ObservationWindow:
    """The last ``window`` flat env observations (:meth:`~.direct.HandoverDirectEnv.flatten`), oldest first, zeros
    before an episode's first: what the end-to-end baselines read (``VecFrameStack``)."""

    def __init__(self, driver, window: int):
        from collections import deque

        self.driver, self.window = driver, int(window)
        self.history: deque = deque(maxlen=self.window)

    def clear(self) -> None:
        self.history.clear()

    def push(self) -> np.ndarray:
        """Add the driver's current observation; the window ``(window · F,)`` float32."""
        from wtfg.tasks.handover.direct import HandoverDirectEnv

        obs = HandoverDirectEnv.flatten(self.driver.obs)
        self.history.append(obs)
        frames = [np.zeros_like(obs)] * (self.window - len(self.history)) + list(self.history)
        return np.concatenate(frames).astype(np.float32)


class SampledSelectorPolicy:
    """A known handover policy for the evidence's sanity check: a fixed network scores each arm's seven candidates
    and "stay", and the arm's choice is sampled from ``softmax(logits / temperature)`` over the valid ones.

    ``scorer`` maps a one-row :class:`PolicyDataset` to ``(1, 8)`` logits, as the evidence classes' own networks
    do: it reads ``inputs["features"]`` (the LD selector's 55 inputs, for a known world/task policy) or ``raw``
    (the observation window, for a known end-to-end one), and ``available``. The chosen candidate is executed
    by the LD selector's controller (:class:`~.learned.SelectorPolicy`). The scorer runs in float64 (its
    parameters are converted, as the classes fit them). Episode ``e`` samples with the seed
    ``1_000_003 · seed + e``: the same seeds give the same decisions.
    """

    def __init__(self, scorer, driver, *, temperature: float, seed: int = 0, window: int | None = None):
        from wtfg.tasks.handover.learned import SelectorPolicy

        from wtfg.end_to_end import WINDOW

        self.scorer = scorer.double().eval()
        self.sampler = SampledBehaviour(greedy=False, temperature=temperature, seed=seed)
        self.frames = ObservationWindow(driver, window or WINDOW)
        self.episodes = -1
        self._act = SelectorPolicy(scorer)  # its controller and step records; `choose` is this class's
        self._act.choose = self.choose

    @property
    def records(self):
        return self._act.records

    def reset(self, frame=None) -> None:
        self._act.reset(frame)
        self.frames.clear()
        self.episodes += 1
        self.sampler.reset(self.episodes)

    def choose(self, graph, result, arm_index: int):
        from wtfg.tasks.handover.learned import STAY, arm_inputs

        x, mask, cand = arm_inputs(graph, result, arm_index)
        if not bool(cand.valid.any()):
            return None, cand
        available = torch.as_tensor(mask).view(1, -1)
        row = PolicyDataset(context=torch.zeros(1, 1), choices=torch.tensor([STAY]),
                            gradients=torch.zeros(1, STAY + 1, 3), available=available,
                            raw=torch.as_tensor(self._window).view(1, -1),
                            inputs={"features": torch.as_tensor(x).view(1, -1), "mask": available})
        with torch.no_grad():
            pick = int(self.sampler.pick(self.scorer(row), available)[0])
        return (None if pick == STAY else pick), cand

    def __call__(self, graph, result, previous):
        self._window = self.frames.push()
        return self._act(graph, result, previous)


class _Recorder:
    """Wraps a handover action rule; after each of its steps keeps one row per arm that chose (see
    :class:`HandoverDecisions`). The choice is the policy's own (AICON's steepest path, the selector's pick
    or "stay"), or for the expert the argmax of its command's soft label with "stay" (:func:`~.learned.stay_label`;
    a fast command the candidates do not explain is not kept)."""

    def __init__(self, policy, driver, window: int, every: int = 1):
        from wtfg.tasks.handover.controller import ControllerConfig

        self.policy, self.driver, self.window, self.every = policy, driver, window, every
        self.speed = ControllerConfig().speed
        self.frames = ObservationWindow(driver, window)
        self.rows: dict[str, list] = {k: [] for k in DECISION_FIELDS}
        self.episode = -1

    def reset(self, frame=None) -> None:
        self.policy.reset(frame)
        self.frames.clear()
        self.episode += 1

    def __call__(self, graph, result, previous):
        from wtfg.tasks.handover.layout import ARMS
        from wtfg.tasks.handover.learned import STAY, arm_inputs, stay_label

        window = self.frames.push()
        out = self.policy(graph, result, previous)
        record = self.policy.records[-1]
        if result.step % self.every:
            return out
        for i, arm in enumerate(ARMS):
            cand = record.candidates[arm]
            if not bool(cand.valid.any()):
                continue
            if arm in record.choice:
                choice = STAY if record.choice[arm] is None else int(record.choice[arm])
            else:
                label = record.labels.get(arm)
                y = stay_label(None if label is None else label.label, record.commands[arm], cand.gains.numpy(),
                               self.speed)
                if y is None:
                    continue
                choice = int(np.argmax(y))
            x, mask, _ = arm_inputs(graph, result, i, cand)
            gradients = np.zeros((STAY + 1, 3))
            gradients[: len(cand.gradients)] = cand.gradients.numpy()
            for k, v in (("features", x), ("mask", mask), ("gradients", gradients),
                         ("raw", window), ("choices", choice),
                         ("episode", self.episode), ("step", result.step), ("arm", i)):
                self.rows[k].append(v)
        return out


def record_handover_decisions(policy, seeds, *, window: int | None = None, every: int = 1, env=None,
                              name: str | None = None, progress: bool = False) -> HandoverDecisions:
    """Play one handover episode per seed with ``policy`` through the handover graph and keep its decisions
    (:class:`HandoverDecisions`).

    ``policy``: ``aicon``, ``expert``, the shipped ``ld`` or ``rl`` selector, or a callable ``driver -> action
    rule`` whose rule keeps :class:`~.policies.StepRecord` s in ``records`` (e.g. a :class:`SampledSelectorPolicy`);
    ``name`` labels such a recording (default ``"known"``). ``every``: keep the decisions of every ``every``-th
    step only (consecutive steps of an arm repeat the same choice; the policy still acts at every step).
    ``env``: the :class:`~.config.EnvConfig` (default: the training distribution's).
    """
    from tqdm import tqdm
    from wtfg.tasks.handover.config import EnvConfig
    from wtfg.tasks.handover.episodes import HandoverEpisodes, make_policy

    from wtfg.end_to_end import WINDOW
    from wtfg.episodes import play

    if isinstance(policy, str):
        if policy not in ("aicon", "expert", "ld", "rl"):
            raise ValueError(f"policy must be one of aicon, expert, ld, rl or a callable driver -> action rule, "
                             f"got {policy!r}")
        name = name or policy
    elif not callable(policy):
        raise TypeError(f"policy must be a name or a callable driver -> action rule, got {type(policy).__name__}")
    name = name or "known"
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    episodes = HandoverEpisodes({"env": env or EnvConfig()})
    try:
        rule = make_policy(policy, episodes.driver) if isinstance(policy, str) else policy(episodes.driver)
        recorder = _Recorder(rule, episodes.driver, window or WINDOW, every)
        for seed in tqdm(list(seeds), desc=f"recording handover {name}", disable=not progress):
            play(episodes, recorder, int(seed), keep=False)
    finally:
        episodes.close()
    if not recorder.rows["choices"]:
        raise DatasetError(f"{name} made no decision in these episodes: play more or longer ones")
    return HandoverDecisions({k: np.asarray(v) for k, v in recorder.rows.items()}, window or WINDOW, name)
