"""Decisions recorded through a task's own graph: the data task-scale evidence explains.

:func:`record_decisions` plays episodes of a task's modulator env (a
:class:`wtfg.rollouts.GraphModulatorEnv`, the env PPO trains the task factor on) with a
:class:`Behaviour` choosing each acting robot's path, and keeps one row per (step, robot):

* ``inputs`` — the :class:`wtfg.modulator.ModulatorInput` the task factor saw (one team), and
  which robot decided (the input of :class:`wtfg.evidence.networks.ModulatorClass`);
* ``raw`` — the last ``window`` raw observations of the env (:meth:`raw_observation`, what the
  end-to-end baselines read; zeros before the episode's first decision), oldest first;
* ``gradients``/``available`` — the robot's path features' first two components (the scaled path
  gradients, :class:`wtfg.modulator.SelectorGainHead`'s reading) and its available paths;
* ``choices`` — the path the behaviour chose; ``episode`` and ``step``.

Behaviours: :class:`ExpertBehaviour` (the env's ``expert()``: expert demonstrations),
:class:`SteepestBehaviour` (AICON's steepest path), :class:`ModulatorBehaviour` (a
:class:`~wtfg.modulator.PathModulator`: the shipped learned policies, greedy; or a modulator with
fixed weights, sampled, for the sanity check), :class:`NetworkBehaviour` (any network on the
rows, e.g. an end-to-end scorer with fixed weights).

:meth:`Decisions.dataset` turns the rows into a :class:`~wtfg.evidence.dataset.PolicyDataset`
(raw observations and the reference classes' context standardised; the modulator's inputs as it
saw them); :meth:`Decisions.save`/:meth:`Decisions.load` keep them as one ``.npz``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from wtfg.evidence.dataset import DatasetError, PolicyDataset
from wtfg.evidence.tasks import standardise, unit_median_norm

FIELDS = ("robots", "context", "paths", "robot_mask", "path_mask", "robot", "raw", "choices", "episode", "step")


class Behaviour:
    """Chooses a path for every robot of one team. :meth:`choose` returns ``(R,)`` path indices (``-1``: the
    robot does not act) and ``(R,)`` gains; :meth:`reset` starts an episode."""

    name = "behaviour"

    def reset(self, seed: int) -> None:
        """A new episode (seeded behaviours reseed here)."""

    def choose(self, env, inp, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError


def _kappa(env) -> float:
    kappa = getattr(env, "kappa_base", None)
    if kappa is None:
        raise TypeError(f"{type(env).__name__} has no kappa_base: give the behaviour its gain")
    return float(kappa)


class ExpertBehaviour(Behaviour):
    """The env's expert oracle (``env.expert()``), at the task's base gain."""

    name = "expert"

    def choose(self, env, inp, window):
        label = torch.as_tensor(env.expert(), dtype=torch.long).view(-1)
        selection = torch.full((inp.robots.shape[1],), -1, dtype=torch.long)
        selection[: len(label)] = label
        return selection, torch.full(selection.shape, _kappa(env))


class SteepestBehaviour(Behaviour):
    """AICON's rule: each robot follows its available path of the largest gradient (features' first two components)."""

    name = "aicon"

    def choose(self, env, inp, window):
        norms = inp.paths[0, :, :, :2].norm(dim=-1).masked_fill(~inp.path_mask[0], -1.0)
        selection = torch.where(inp.path_mask[0].any(-1), norms.argmax(-1), -1)
        return selection, torch.full(selection.shape, _kappa(env))


class SampledBehaviour(Behaviour):
    """A behaviour that picks greedily or samples ``softmax(logits / temperature)``; ``reset(e)`` seeds its
    generator with ``1_000_003 · seed + e`` for episode ``e``."""

    def __init__(self, greedy: bool, temperature: float, seed: int):
        if not temperature > 0:
            raise ValueError(f"temperature must be positive, got {temperature}")
        self.greedy, self.temperature, self.seed = greedy, float(temperature), int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def reset(self, seed):
        self.generator.manual_seed(1_000_003 * self.seed + int(seed))

    def pick(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``(R, P)`` logits → ``(R,)`` choices (``-1`` where nothing is available)."""
        logits = (logits / self.temperature).masked_fill(~mask, -torch.inf)
        acting = mask.any(-1)
        if self.greedy:
            pick = logits.argmax(-1)
        else:
            probs = torch.softmax(logits.masked_fill(~acting.unsqueeze(-1), 0.0).double(), -1)
            pick = torch.multinomial(probs, 1, generator=self.generator).squeeze(-1)
        return torch.where(acting, pick, -1)


class ModulatorBehaviour(SampledBehaviour):
    """A :class:`wtfg.modulator.PathModulator`'s selector: greedy (how the trained policies act) or sampled
    from ``softmax(logits / temperature)`` (a known world/task policy); its gain head's mean gain."""

    name = "modulator"

    def __init__(self, modulator, *, greedy: bool = True, temperature: float = 1.0, seed: int = 0):
        super().__init__(greedy, temperature, seed)
        self.modulator = modulator.eval()

    def choose(self, env, inp, window):
        with torch.no_grad():
            h, e = self.modulator.embed(inp)
            logits = self.modulator.head.logits(h, e, inp.path_mask, inp.paths)[0]
            loc, _ = self.modulator.head.gain(h).unbind(-1)
        gain = self.modulator.head.kappa_base + (loc[0] if self.modulator.head.has_gain else torch.zeros_like(loc[0]))
        return self.pick(logits, inp.path_mask[0]), gain


class NetworkBehaviour(SampledBehaviour):
    """Any network on a one-row :class:`PolicyDataset` (``raw`` the window, ``inputs`` the modulator's): e.g. the
    scorer of :class:`wtfg.evidence.networks.EndToEndClass` with fixed weights (a known end-to-end policy).

    ``paths``: the path slots the network scores (an episode with fewer has the rest unavailable).
    """

    name = "network"

    def __init__(self, network, *, paths: int, greedy: bool = False, temperature: float = 1.0, seed: int = 0):
        super().__init__(greedy, temperature, seed)
        self.network, self.paths = network, int(paths)

    def choose(self, env, inp, window):
        p = inp.path_mask.shape[2]
        if p > self.paths:
            raise ValueError(f"the network scores {self.paths} paths, the env offers {p}")
        rows = []
        for r in range(inp.robots.shape[1]):
            mask = inp.path_mask[0, r]
            if not bool(inp.robot_mask[0, r]) or not bool(mask.any()):
                rows.append(torch.zeros(p))
                continue
            available = torch.zeros(1, self.paths, dtype=torch.bool)
            available[0, :p] = mask
            gradients = torch.zeros(1, self.paths, 2)
            gradients[0, :p] = inp.paths[0, r, :, :2]
            data = _rows_dataset({"robots": inp.robots, "context": inp.context, "paths": inp.paths,
                                  "robot_mask": inp.robot_mask, "path_mask": inp.path_mask,
                                  "robot": torch.tensor([r])}, window.reshape(1, -1), available, gradients)
            with torch.no_grad():
                rows.append(self.network(data)[0, :p].float())
        logits = torch.stack(rows)
        return self.pick(logits, inp.path_mask[0]), torch.full((len(rows),), _kappa(env))


def _rows_dataset(inputs, raw, available, gradients) -> PolicyDataset:
    """Rows to score (not to explain): each row's 'choice' is a placeholder, its first available path."""
    n = len(raw)
    return PolicyDataset(context=torch.zeros(n, 1), choices=available.long().argmax(-1), gradients=gradients,
                         available=available, raw=raw, inputs=inputs)


@dataclass
class Decisions:
    """Recorded rows (module docstring): ``arrays`` by :data:`FIELDS`, ``window`` raw observations per row."""

    arrays: dict[str, np.ndarray]
    window: int
    behaviour: str = ""

    fields = FIELDS
    """The arrays a file of this kind must hold (a task's own decisions, e.g. the handover's, name theirs)."""

    def __len__(self) -> int:
        return len(self.arrays["choices"])

    @property
    def episodes(self) -> np.ndarray:
        return np.unique(self.arrays["episode"])

    def subset(self, rows) -> Decisions:
        return type(self)({k: v[rows] for k, v in self.arrays.items()}, self.window, self.behaviour)

    def resample(self, seed: int) -> Decisions:
        """Whole episodes drawn with replacement (a bootstrap replicate; rows of an episode stay together)."""
        rng = np.random.default_rng(seed)
        eps = self.episodes
        pick = rng.choice(eps, size=len(eps), replace=True)
        rows = np.concatenate([np.flatnonzero(self.arrays["episode"] == e) for e in pick])
        return self.subset(rows)

    def raw_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Per observation feature: the mean and the standard deviation (1 where constant) of each row's newest
        observation (what :meth:`dataset` and a known end-to-end generator standardise with)."""
        current = self.arrays["raw"].reshape(len(self), self.window, -1)[:, -1].astype(float)
        std = current.std(0)
        return current.mean(0), np.where(std > 1e-12, std, 1.0)

    def standardised_raw(self) -> np.ndarray:
        """``(N, W·F)`` the raw windows standardised by :meth:`raw_statistics` (zero frames kept zero)."""
        raw = self.arrays["raw"].reshape(len(self), self.window, -1).astype(float)
        return standardise_windows(raw, *self.raw_statistics()).reshape(len(self), -1)

    def dataset(self) -> PolicyDataset:
        """The rows as a :class:`PolicyDataset` (raw windows standardised per observation feature, zeros kept
        where an episode had not begun; ``context`` = the deciding robot's features and the team context,
        standardised; gradients divided by their median norm)."""
        a = self.arrays
        n = len(self)
        if n == 0:
            raise DatasetError("no decisions recorded: play more (or longer) episodes")
        rows = np.arange(n)
        robot = a["robot"].astype(int)
        context = np.concatenate([a["robots"][rows, robot], a["context"]], axis=1)
        paths = a["paths"][rows, robot]
        available = a["path_mask"][rows, robot].astype(bool)
        gradients = unit_median_norm(paths[..., :2].astype(float), available)
        t = lambda x: torch.as_tensor(np.asarray(x))  # noqa: E731
        inputs = {"robots": t(a["robots"]), "context": t(a["context"]), "paths": t(a["paths"]),
                  "robot_mask": t(a["robot_mask"]).bool(), "path_mask": t(a["path_mask"]).bool(), "robot": t(robot)}
        return PolicyDataset(context=t(standardise(context)), choices=t(a["choices"]).long(), gradients=t(gradients),
                             available=t(available), raw=t(self.standardised_raw()), inputs=inputs)

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (``.npz``) atomically."""
        import os

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        part = path.with_name(path.name + ".part")
        with open(part, "wb") as f:
            np.savez_compressed(f, window=self.window, behaviour=self.behaviour, **self.arrays)
        os.replace(part, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Decisions:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no {path}: record decisions first (wtfg.evidence.decisions.record_decisions)")
        with np.load(path) as z:
            missing = [k for k in cls.fields if k not in z.files]
            if missing:
                raise ValueError(f"{path} lacks {missing}: not a {cls.__name__} file")
            return cls({k: z[k] for k in cls.fields}, int(z["window"]), str(z["behaviour"]))


def standardise_windows(raw, mean, std):
    """``(N, W, F)`` raw windows (numpy or torch) standardised per feature; all-zero frames (before an episode's
    first observation) stay zero."""
    return ((raw - mean) / std) * (raw != 0).any(-1)[..., None]


def record_decisions(env, behaviour: Behaviour, seeds, *, window: int | None = None, max_rows: int | None = None,
                     progress: bool = False) -> Decisions:
    """Play one episode per seed of ``env`` (a :class:`wtfg.rollouts.GraphModulatorEnv` with
    :meth:`raw_observation`) with ``behaviour``; returns the rows (module docstring).

    The env plays every count on its largest structure where it can (``share_structure``), so rows of
    different episodes have the same robot and path slots. Stops early once ``max_rows`` rows are kept.
    """
    from tqdm import tqdm

    from wtfg.end_to_end import WINDOW
    from wtfg.modulator import Decision

    window = window or WINDOW
    if not hasattr(env, "raw_observation"):
        raise TypeError(f"{type(env).__name__} has no raw_observation(): the end-to-end classes read it")
    getattr(env, "share_structure", lambda: False)()
    rows: dict[str, list] = {k: [] for k in FIELDS}
    seeds = list(seeds)
    for episode, seed in enumerate(tqdm(seeds, desc=f"recording {behaviour.name}", disable=not progress)):
        behaviour.reset(seed)
        inp = env.reset(seed)
        history: deque = deque(maxlen=window)
        step, done = 0, False
        while not done:
            obs = torch.as_tensor(np.asarray(env.raw_observation(), dtype=np.float64))
            history.append(obs)
            frames = [torch.zeros_like(obs)] * (window - len(history)) + list(history)
            win = torch.stack(frames)
            selection, gain = behaviour.choose(env, inp, win)
            for r in range(len(selection)):
                k = int(selection[r])
                if k < 0 or not bool(inp.robot_mask[0, r]) or not bool(inp.path_mask[0, r, k]):
                    continue
                for name, value in (("robots", inp.robots[0]), ("context", inp.context[0]),
                                    ("paths", inp.paths[0]), ("robot_mask", inp.robot_mask[0]),
                                    ("path_mask", inp.path_mask[0])):
                    rows[name].append(value.numpy())
                rows["robot"].append(r)
                rows["raw"].append(win.reshape(-1).numpy().astype(np.float32))
                rows["choices"].append(k)
                rows["episode"].append(episode)
                rows["step"].append(step)
            n = inp.robots.shape[1]
            action = torch.stack((selection.view(1, n).float(), torch.zeros(1, n)), dim=-1)
            zero = torch.zeros(1, n)
            inp, _, terminated, truncated, _ = env.step(Decision(action=action, log_prob=zero, entropy=zero,
                                                                 selection=selection.view(1, n),
                                                                 gain=gain.view(1, n).float()))
            done, step = terminated or truncated, step + 1
        if max_rows is not None and len(rows["choices"]) >= max_rows:
            break
    if not rows["choices"]:
        raise DatasetError(f"{behaviour.name} made no decision in {len(seeds)} episodes: play more or longer ones")
    arrays = {k: _stack_padded(v) if k in ("robots", "context", "paths", "robot_mask", "path_mask", "raw")
              else np.asarray(v) for k, v in rows.items()}
    return Decisions(arrays, window, behaviour.name)


def _stack_padded(values: list[np.ndarray]) -> np.ndarray:
    """Stack arrays whose robot or path axes differ between episodes (counts vary), zero-padded (masks False)."""
    shape = np.max([v.shape for v in values], axis=0)
    out = np.zeros((len(values), *shape), dtype=values[0].dtype)
    for i, v in enumerate(values):
        out[(i, *(slice(0, m) for m in v.shape))] = v
    return out
