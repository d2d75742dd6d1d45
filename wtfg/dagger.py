"""DAgger for the gradient-path modulator: imitate an expert oracle on the learner's own states.

The 2-D tasks' learning from demonstrations (paper appendix E.3) gives the modulator a dense
per-robot teaching signal: the oracle's path for every robot at every step. The paper adds it as
a bonus to PPO's reward (:class:`wtfg.supervised.ExpertBonus`); here it is used directly, as
dataset aggregation (Ross et al., 2011):

* round 0 executes the oracle's choices (demonstrations); round ``r ≥ 1`` executes, per robot and
  step, the oracle's choice with probability ``β^r`` and the learner's greedy choice otherwise;
* every visited state is labelled with the oracle's choice and kept;
* after each round the selector is refitted on everything kept (cross-entropy on the oracle's
  path, plus a term that keeps the gain head at ``κ_base``, the gain every analytical policy uses).

Any :class:`wtfg.ppo.ModulatorEnv` with ``expert() → (N,)`` path indices (``-1``: nothing to
follow) can be trained: :func:`train_dagger` writes ``curve.csv`` (one row per round, with the
``frames`` and ``mean_return`` columns the training-curve panel reads) and ``model.pt``.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from wtfg.config import option
from wtfg.evaluation import write_table
from wtfg.modulator import Decision, ModulatorInput, PathModulator
from wtfg.ppo import pad_inputs


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger's budget and fit (each one a field of the task's LD trainer)."""

    rounds: int = option(8, "DAgger rounds (round 0 follows the oracle)")
    episodes: int = option(4, "episodes collected per round")
    beta: float = option(0.5, "share of oracle choices executed in round 1, multiplied by itself each round")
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
    """DAgger on ``env.expert()`` into ``out`` (``curve.csv`` per round, ``model.pt``); returns the record.

    ``curve.csv``: team steps so far (``frames``), episodes, the share ``beta`` of oracle choices
    executed, the learner's greedy ``agreement`` with the oracle on that round's states (before it
    is refitted on them), the round's ``mean_return`` and the means of its episodes' final metrics,
    the fit's loss and training accuracy, wall time.
    """
    from tqdm import tqdm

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
    data_in, data_lab, data_ok, curve = [], [], [], []
    frames = episodes = 0
    t0 = time.perf_counter()
    for r in tqdm(range(config.rounds), desc="DAgger", disable=not progress):
        beta = 1.0 if r == 0 else config.beta ** r
        played = []
        for _ in range(config.episodes):
            e = dagger_episode(env, policy.eval(), seed * 1_000_003 + episodes, beta, rng)
            data_in += e["inputs"]
            data_lab += e["labels"]
            data_ok += e["valid"]
            played.append(e)
            frames += e["steps"]
            episodes += 1
        batch = pad_inputs(data_in)
        N = batch.robots.shape[1]
        labels, valid = _pad(data_lab, N, -1), _pad(data_ok, N, False)
        policy.train()
        for _ in range(config.epochs):
            total = hits = count = 0.0
            for idx in torch.randperm(len(data_in), generator=g).split(config.batch):
                loss, h = imitation_loss(policy, batch.index(idx), labels[idx], valid[idx])
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
                opt.step()
                total += loss.item() * len(idx)
                hits += int(h.sum())
                count += int(valid[idx].sum())
        if not math.isfinite(total):
            raise FloatingPointError(f"DAgger round {r}: the imitation loss is not finite ({total})")
        steps = max(sum(e["steps"] for e in played), 1)
        curve.append({"round": r, "frames": frames, "episodes": episodes, "beta": beta,
                      "agreement": sum(e["steps"] * e["agreement"] for e in played) / steps,
                      "mean_return": float(np.mean([e["return"] for e in played])), **_episode_metrics(played),
                      "loss": total / len(data_in), "train_accuracy": hits / max(count, 1),
                      "wall_s": time.perf_counter() - t0})
        write_table(out / "curve.csv", curve)
    policy.eval()
    save_checkpoint(out / "model.pt", {"task": task, "method": "ld", "spec": {"kind": "modulator"},
                                       "state_dict": policy.state_dict()})
    return {"trainer": "dagger", "rounds": config.rounds, "frames": frames, "episodes": episodes,
            "labelled_robot_steps": int(sum(int(v.sum()) for v in data_ok)), "dagger": asdict(config),
            "final_agreement": curve[-1]["agreement"], "final_train_accuracy": curve[-1]["train_accuracy"]}
