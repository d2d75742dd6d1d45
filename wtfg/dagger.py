"""DAgger (dataset aggregation, Ross et al., 2011): the one loop, :func:`dagger`, of every task's LD.

The loop owns the schedule. Round ``k = 0, 1, …, R − 1`` rolls episodes out with the mixing
probability

    β_0 = 1,    β_k = β^k  (k ≥ 1),

i.e. at each decision the expert's choice is executed with probability ``β_k`` and the current
learner's ``π_{k−1}`` otherwise (round 0 is the expert's demonstrations; the geometric decay hands
the later rounds to the learner, so the states *it* reaches are visited and labelled). Every
visited state is labelled by the expert, whoever acted, and the labelled rows are aggregated,

    D_0 = d_0,    D_k = D_{k−1} ∪ d_k,

and after each round the learner is fitted on everything kept, ``π_k = fit(D_k)``; ``π_k`` drives
round ``k + 1``. After each round the loop appends the task's record of it (``round`` first) to the
records and, given a ``curve`` path, rewrites that table.

Each task supplies what differs: how one round's rows are collected given ``β_k`` and the current
model (``collect``), how a model is fitted on the aggregated rows (``fit``: a fresh model or the
given one trained further), how two rounds' rows merge (``merge``, default :func:`merge_rows`), and
optionally the record of a round and per-round checkpoints. :func:`train_dagger` below is the
loop for a gradient-path modulator on any :class:`wtfg.ppo.ModulatorEnv` with an oracle (the
pressure plate's LD); a task whose learner differs supplies its own collection and fit (the
handover's per-arm selector, refitted from fresh weights on soft labels each round).

The 2-D tasks' learning from demonstrations (paper appendix E.3) gives the modulator a dense
per-robot teaching signal: the oracle's path for every robot at every step. The paper adds it as
a bonus to PPO's reward (:class:`wtfg.supervised.ExpertBonus`); :func:`train_dagger` uses it
directly:

* the mixing is per robot and step: the oracle's choice with probability ``β_k`` (where the robot
  acts and the oracle names an available path), the learner's greedy choice otherwise;
* every visited state is labelled with the oracle's choice and kept;
* after each round the same selector is trained further on everything kept (cross-entropy on the
  oracle's path, plus a term that keeps the gain head at ``κ_base``, the gain every analytical
  policy uses), with one Adam optimiser over all rounds.

Any :class:`wtfg.ppo.ModulatorEnv` with ``expert() → (N,)`` path indices (``-1``: nothing to
follow) can be trained: :func:`train_dagger` writes ``curve.csv`` (one row per round, with the
``frames`` and ``mean_return`` columns the training-curve panel reads) and ``model.pt``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wtfg.config import option
from wtfg.evaluation import write_table
from wtfg.modulator import Decision, ModulatorInput, PathModulator
from wtfg.ppo import pad_inputs


@dataclass(frozen=True)
class Round:
    """One finished DAgger round, as :func:`dagger` hands it to the task's ``record`` and ``checkpoint``.

    Attributes:
        index: ``k`` (0: the expert's demonstrations).
        beta: ``β_k``, the probability with which the expert's choice was executed.
        collected: what the task's ``collect`` returned beside the round's rows (e.g. episode records).
        rows: the aggregated rows ``D_k``.
        model: ``π_k``, fitted on ``rows``.
        fit: what the task's ``fit`` returned beside the model (e.g. its loss).
    """

    index: int
    beta: float
    collected: Any
    rows: Any
    model: Any
    fit: Any


def mixing(beta: float, k: int) -> float:
    """``β_k``: 1 in round 0 (the expert's demonstrations), ``beta ** k`` after."""
    return 1.0 if k == 0 else beta ** k


def _size(rows: dict) -> int:
    return max((len(v) for v in rows.values()), default=0)


def merge_rows(a: dict, b: dict) -> dict:
    """``D_{k−1} ∪ d_k`` for rows kept as a dict of equally long columns: lists joined, arrays and
    tensors concatenated along their first axis, key by key; an empty side (no rows) is dropped."""
    if not _size(a):
        return b
    if not _size(b):
        return a
    out = {}
    for k, x in a.items():
        y = b[k]
        if isinstance(x, list):
            out[k] = x + list(y)
        elif isinstance(x, torch.Tensor):
            out[k] = torch.cat([x, y])
        else:
            out[k] = np.concatenate([x, y])
    return out


def dagger(collect: Callable[[int, float, Any], tuple[Any, Any]], fit: Callable[[int, Any, Any], tuple[Any, Any]],
           *, rounds: int, beta: float, model: Any = None, merge: Callable[[Any, Any], Any] = merge_rows,
           record: Callable[[Round], dict] | None = None, checkpoint: Callable[[Round], None] | None = None,
           curve: str | Path | None = None, progress: bool = False) -> tuple[Round, list[dict]]:
    """Run ``rounds`` DAgger rounds (module docstring); returns the last :class:`Round` and the records.

    Args:
        collect: ``collect(k, β_k, model) → (rows, info)``: round ``k``'s labelled rows ``d_k``, its
            episodes rolled out executing the expert with probability ``β_k`` and ``model`` otherwise.
        fit: ``fit(k, D_k, model) → (model, info)``: the model ``π_k`` fitted on the aggregated rows.
        rounds: ``R``, round 0 (the demonstrations) included; at least 1.
        beta: ``β`` of the schedule ``β_k = β^k``, in ``[0, 1]``.
        model: the model round 0 is given (``None``: there is none yet; the expert acts alone).
        merge: ``merge(D_{k−1}, d_k) → D_k``.
        record: ``record(round) → dict``: the round's entry of the records (the loop puts
            ``round: k`` first); none kept without it.
        checkpoint: ``checkpoint(round)``, called after each round (e.g. to save ``D_k`` and ``π_k``).
        curve: a CSV table rewritten with the records after each round.
        progress: a progress bar over the rounds.
    """
    from tqdm import tqdm

    if rounds < 1:
        raise ValueError(f"DAgger needs rounds >= 1 (round 0 is the demonstrations), got {rounds}")
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"DAgger needs 0 <= beta <= 1, got beta {beta}")
    rows, records, last = None, [], None
    for k in tqdm(range(rounds), desc="DAgger", disable=not progress):
        b = mixing(beta, k)
        new, collected = collect(k, b, model)
        rows = new if rows is None else merge(rows, new)
        model, fitted = fit(k, rows, model)
        last = Round(k, b, collected, rows, model, fitted)
        if record is not None:
            records.append({"round": k, **record(last)})
            if curve is not None:
                write_table(Path(curve), records)
        if checkpoint is not None:
            checkpoint(last)
    return last, records


# The 2-D tasks' gradient-path modulator: its collection (dagger_episode) and fit (imitation_loss).


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger's budget and fit (each one a field of the task's LD trainer)."""

    rounds: int = option(8, "DAgger rounds (round 0 follows the oracle)")
    episodes: int = option(4, "episodes collected per round")
    beta: float = option(0.5, "share of oracle choices executed in round 1; round k executes beta**k")
    epochs: int = option(20, "passes over the aggregated labels after each round")
    batch: int = option(256, "team steps per minibatch")
    lr: float = option(1e-3, "Adam learning rate")

    def check(self) -> None:
        """Raise ``ValueError`` naming an impossible setting."""
        if min(self.rounds, self.episodes, self.epochs, self.batch) < 1:
            raise ValueError(f"DAgger needs rounds, episodes, epochs and batch >= 1, got {self.rounds}, "
                             f"{self.episodes}, {self.epochs}, {self.batch}")
        if not 0.0 <= self.beta <= 1.0 or not self.lr > 0:
            raise ValueError(f"DAgger needs 0 <= beta <= 1 and lr > 0, got beta {self.beta}, lr {self.lr}")


def imitation_loss(policy: PathModulator, inp: ModulatorInput, labels: torch.Tensor,
                   valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The imitation loss on ``labels (B, N)`` over ``valid (B, N)``, and the greedy hits ``(B, N)``.

    Mean cross-entropy of the selector plus the squared mean gain offset ``Δκ / κ_base``: the
    oracle's robots follow their goal with ``κ_base``, and the gain head shares the robot embedding
    that the selection loss moves, so without the term nothing would hold its greedy ``Δκ`` near 0.
    """
    h, e = policy.embed(inp)
    select, gain = policy.head.distributions(h, e, inp.path_mask, inp.paths)
    log_prob = select.log_prob(labels.clamp(min=0))
    m = valid.to(log_prob.dtype)
    hits = (select.probs.argmax(-1) == labels) & valid
    n = m.sum().clamp(min=1.0)
    return (-(log_prob * m).sum() + ((gain.mean / policy.head.kappa_base) ** 2 * m).sum()) / n, hits


def dagger_episode(env, policy: PathModulator, seed: int, beta: float, rng: np.random.Generator) -> dict:
    """One episode executing, per robot and step, the oracle's choice with probability ``beta`` (where the
    robot acts and the oracle's path is available) and the learner's greedy one otherwise.

    Returns ``inputs``, ``labels`` and ``valid`` (per step), and the episode's ``steps``, the learner's
    greedy ``agreement`` with the oracle on the valid robot-steps, its ``return`` (mean over robots)
    and the env's final ``info``.
    """
    inp, done = env.reset(seed), False
    inputs, labels, valid, hits, ret, info = [], [], [], 0, 0.0, {}
    while not done:
        label = torch.as_tensor(env.expert(), dtype=torch.long).view(-1)
        with torch.no_grad():
            d = policy(inp, greedy=True)
        n = len(label)
        known = label >= 0
        ok = inp.acting[0, :n] & known & inp.path_mask[0, torch.arange(n), label.clamp(min=0)]
        own = d.selection[0, :n]
        take = ok & torch.as_tensor(rng.random(n) < beta)
        sel = torch.where(take, label, own)
        hits += int(((own == label) & ok).sum())
        inputs.append(inp)
        labels.append(label)
        valid.append(ok)
        step = Decision(action=d.action, log_prob=d.log_prob, entropy=d.entropy, selection=sel.view(1, n),
                        gain=d.gain)
        inp, reward, terminated, truncated, info = env.step(step)
        done = terminated or truncated
        ret += float(torch.as_tensor(reward, dtype=torch.float64).mean())
    counted = int(sum(int(v.sum()) for v in valid))
    return {"inputs": inputs, "labels": labels, "valid": valid, "steps": len(inputs),
            "agreement": hits / max(counted, 1), "return": ret, "info": info}


def _pad(rows: list[torch.Tensor], n: int, fill) -> torch.Tensor:
    out = torch.full((len(rows), n), fill, dtype=rows[0].dtype)
    for k, r in enumerate(rows):
        out[k, : len(r)] = r
    return out


def _episode_metrics(episodes: list[dict]) -> dict:
    """Means of the numeric final-``info`` entries the round's episodes share (e.g. efficiency, stage)."""
    keys = set.intersection(*(set(e["info"]) for e in episodes)) if episodes else set()
    out = {}
    for k in sorted(keys):
        v = [e["info"][k] for e in episodes]
        if all(isinstance(x, (int, float, bool)) and not isinstance(x, str) for x in v):
            out[f"mean_{k}"] = float(np.mean(v))
    return out


def train_dagger(policy: PathModulator, env, out, *, config: DaggerConfig | None = None, seed: int = 0,
                 task: str = "", progress: bool = False) -> dict:
    """DAgger (:func:`dagger`) on ``env.expert()`` into ``out`` (``curve.csv``, ``model.pt``); returns the record.

    Round ``k`` plays ``config.episodes`` episodes (:func:`dagger_episode`, seeds
    ``1000003·seed + e`` for the ``e``-th episode of the run) with ``β_k = config.beta^k``; the
    fit trains ``policy`` further for ``config.epochs`` passes over all rows kept (:func:`imitation_loss`).

    ``curve.csv``: team steps so far (``frames``), episodes, the share ``beta`` of oracle choices
    executed, the learner's greedy ``agreement`` with the oracle on that round's states (before it
    is refitted on them), the round's ``mean_return`` and the means of its episodes' final metrics,
    the fit's loss and training accuracy, wall time.
    """
    from wtfg.checkpoint import save_checkpoint

    config = config or DaggerConfig()
    config.check()
    if not hasattr(env, "expert"):
        raise TypeError(f"{type(env).__name__} has no expert(): DAgger needs an expert oracle")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    opt = torch.optim.Adam(policy.parameters(), lr=config.lr)
    rng, g = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    seen = {"frames": 0, "episodes": 0}
    t0 = time.perf_counter()

    def collect(k: int, beta: float, model: PathModulator) -> tuple[dict, list[dict]]:
        rows, played = {"inputs": [], "labels": [], "valid": []}, []
        for _ in range(config.episodes):
            e = dagger_episode(env, model.eval(), seed * 1_000_003 + seen["episodes"], beta, rng)
            for key, kept in rows.items():
                kept += e[key]
            played.append(e)
            seen["frames"] += e["steps"]
            seen["episodes"] += 1
        return rows, played

    def fit(k: int, rows: dict, model: PathModulator) -> tuple[PathModulator, dict]:
        batch = pad_inputs(rows["inputs"])
        N = batch.robots.shape[1]
        labels, valid = _pad(rows["labels"], N, -1), _pad(rows["valid"], N, False)
        model.train()
        for _ in range(config.epochs):
            total = hits = count = 0.0
            for idx in torch.randperm(len(rows["inputs"]), generator=g).split(config.batch):
                loss, h = imitation_loss(model, batch.index(idx), labels[idx], valid[idx])
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
                opt.step()
                total += loss.item() * len(idx)
                hits += int(h.sum())
                count += int(valid[idx].sum())
        if not math.isfinite(total):
            raise FloatingPointError(f"DAgger round {k}: the imitation loss is not finite ({total})")
        return model, {"loss": total / len(rows["inputs"]), "train_accuracy": hits / max(count, 1)}

    def record(r: Round) -> dict:
        played = r.collected
        steps = max(sum(e["steps"] for e in played), 1)
        return {"frames": seen["frames"], "episodes": seen["episodes"], "beta": r.beta,
                "agreement": sum(e["steps"] * e["agreement"] for e in played) / steps,
                "mean_return": float(np.mean([e["return"] for e in played])), **_episode_metrics(played),
                **r.fit, "wall_s": time.perf_counter() - t0}

    last, curve = dagger(collect, fit, rounds=config.rounds, beta=config.beta, model=policy, record=record,
                         curve=out / "curve.csv", progress=progress)
    policy.eval()
    save_checkpoint(out / "model.pt", {"task": task, "method": "ld", "spec": {"kind": "modulator"},
                                       "state_dict": policy.state_dict()})
    return {"trainer": "dagger", "rounds": config.rounds, "frames": seen["frames"], "episodes": seen["episodes"],
            "labelled_robot_steps": int(sum(int(v.sum()) for v in last.rows["valid"])), "dagger": asdict(config),
            "final_agreement": curve[-1]["agreement"], "final_train_accuracy": curve[-1]["train_accuracy"]}
