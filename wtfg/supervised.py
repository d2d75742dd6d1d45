"""Learning from demonstrations: supervised selectors and the expert bonus (paper appendix E.3).

* :func:`fit_selector` — cross-entropy on (hard or soft) expert labels with class-frequency
  weighting, Adam, a cosine-annealed learning rate and an episode-level train/validation split
  (defaults: lr 1e-3, 50 epochs, 80/20), as the paper's supervised baselines and the handover's
  LD selector are trained.
* :class:`ExpertBonus` — the 2-D tasks' LD signal: PPO's per-robot reward plus a bonus (0.3) for
  every robot whose selected path is the one the expert oracle labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from wtfg.config import option
from wtfg.modulator import soft_label_cross_entropy


@dataclass(frozen=True)
class SupervisedConfig:
    """Training of a supervised selector."""

    epochs: int = option(50, "passes over the training episodes")
    lr: float = option(1e-3, "Adam learning rate (cosine-annealed to 0)")
    batch: int = option(256, "samples per minibatch")
    validation: float = option(0.2, "fraction of episodes held out for validation")
    seed: int = option(0, "seed of the split and the minibatch order")


def episode_split(episodes: torch.Tensor, validation: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Boolean ``(train, val)`` sample masks that keep every episode whole on one side."""
    ids = torch.unique(episodes)
    if len(ids) < 2:
        raise ValueError(f"episode_split: need at least 2 episodes to hold some out, got {len(ids)}")
    g = torch.Generator().manual_seed(seed)
    perm = ids[torch.randperm(len(ids), generator=g)]
    n_val = min(max(1, round(validation * len(ids))), len(ids) - 1)
    val = torch.isin(episodes, perm[:n_val])
    return ~val, val


def class_weights(labels: torch.Tensor) -> torch.Tensor:
    """Per-class weights ``∝ 1 / frequency`` (mean 1 over the classes present), from soft labels ``(S, K)``."""
    freq = labels.sum(0)
    w = torch.where(freq > 0, 1.0 / freq.clamp(min=1e-12), torch.zeros_like(freq))
    present = (freq > 0).sum().clamp(min=1)
    return w * present / w.sum()


def one_hot(labels: torch.Tensor, classes: int) -> torch.Tensor:
    """Hard labels ``(S,)`` → soft labels ``(S, K)``."""
    return torch.nn.functional.one_hot(labels.long(), classes).float()


def fit_selector(model: torch.nn.Module, inputs: tuple, labels: torch.Tensor, episodes: torch.Tensor,
                 config: SupervisedConfig | None = None, *, progress: bool = False) -> list[dict]:
    """Fit ``model(*inputs) → log-probabilities (S, K)`` to soft ``labels (S, K)``; returns per-epoch metrics.

    ``inputs`` are tensors with the sample dimension first; the last one is usually the validity
    mask. Each sample is weighted by its label's class weights, so rare choices (open the door,
    hold the plate) are not drowned by common ones.
    """
    from tqdm import tqdm

    config = config or SupervisedConfig()
    if labels.ndim != 2 or not torch.allclose(labels.sum(1), torch.ones(len(labels)), atol=1e-4):
        raise ValueError("fit_selector: labels must be (samples, classes) rows on the simplex "
                         "(use one_hot() for hard labels)")
    train_mask, val_mask = episode_split(episodes, config.validation, config.seed)
    weights = labels @ class_weights(labels[train_mask])
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs)
    g = torch.Generator().manual_seed(config.seed)
    train_idx = torch.nonzero(train_mask).squeeze(1)
    history = []
    for epoch in tqdm(range(config.epochs), desc="fit selector", disable=not progress):
        model.train()
        total = 0.0
        for chunk in train_idx[torch.randperm(len(train_idx), generator=g)].split(config.batch):
            loss = soft_label_cross_entropy(model(*(x[chunk] for x in inputs)), labels[chunk], weights[chunk])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(chunk)
        sched.step()
        history.append({"epoch": epoch + 1, "train_loss": total / len(train_idx), **evaluate(model, inputs, labels,
                                                                                          val_mask)})
    return history


@torch.no_grad()
def evaluate(model, inputs: tuple, labels: torch.Tensor, mask: torch.Tensor) -> dict:
    """Validation loss and accuracy (the argmax hits the label's largest class) on the samples of ``mask``."""
    model.eval()
    log_probs = model(*(x[mask] for x in inputs))
    y = labels[mask]
    return {"val_loss": float(soft_label_cross_entropy(log_probs, y)),
            "val_accuracy": float((log_probs.argmax(1) == y.argmax(1)).float().mean())}


class ExpertBonus:
    """Wraps a :class:`wtfg.ppo.ModulatorEnv` whose ``expert()`` labels the current state, ``(N,)`` path indices.

    Each robot's reward gains ``bonus`` when its selection equals the expert's label.
    """

    def __init__(self, env, bonus: float = 0.3):
        if not hasattr(env, "expert"):
            raise TypeError(f"{type(env).__name__} has no expert(): the expert bonus needs an expert oracle")
        self.env, self.bonus = env, float(bonus)

    @property
    def unwrapped(self):
        """The env this wraps (a vector env reads its batched steps through it)."""
        return getattr(self.env, "unwrapped", self.env)

    def reset(self, seed: int):
        return self.env.reset(seed)

    def step(self, decision):
        labels = torch.as_tensor(self.env.expert())
        obs, reward, terminated, truncated, info = self.env.step(decision)
        return (obs, *self._with_bonus(decision, labels, reward, terminated, truncated, info))

    def act(self, decision):
        """The wrapped env's :meth:`wtfg.rollouts.GraphModulatorEnv.act` with the bonus (in a vector env)."""
        labels = torch.as_tensor(self.env.expert())
        frame, reward, terminated, truncated, info = self.env.act(decision)
        return (frame, *self._with_bonus(decision, labels, reward, terminated, truncated, info))

    def _with_bonus(self, decision, labels, reward, terminated, truncated, info):
        hits = (decision.selection[0] == labels).float()
        reward = torch.as_tensor(reward, dtype=torch.float32) + self.bonus * hits
        return reward, terminated, truncated, {**info, "expert_hits": hits}

    def __getattr__(self, name):  # the wrapped env's phases and state (start, advance, graph, world_key, ...)
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)
