"""The search metrics (paper fig. 3): task efficiency, targets found, episode length, return."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode's outcome.

    Attributes:
        targets: the number of targets ``M``.
        found: how many the ground robot collected.
        steps: the episode length [steps].
        all_found_at: the step at which the last target was collected (``None``: not all were).
        efficiency: the fraction of the rollout's ``max_steps`` left when all targets were
            found, ``(max_steps - all_found_at) / max_steps``; 0 when not all were found.
        episode_return: the team reward summed over the episode.
        collected_at: the step of each target's collection (-1: never).
    """

    targets: int
    found: int
    steps: int
    all_found_at: int | None
    efficiency: float
    episode_return: float
    collected_at: tuple[int, ...]

    def as_dict(self) -> dict:
        """The fields as a JSON-ready dict."""
        return asdict(self)


def task_efficiency(collected_at, max_steps: int) -> float:
    """``(max_steps - t_all) / max_steps`` with ``t_all`` the last collection step; 0 if one is missing."""
    c = np.asarray(collected_at)
    if max_steps <= 0:
        raise ValueError(f"max_steps must be > 0, got {max_steps}")
    if len(c) == 0 or (c < 0).any():
        return 0.0
    return float(max_steps - c.max()) / max_steps


def episode_metrics(collected_at, steps: int, max_steps: int, episode_return: float) -> EpisodeMetrics:
    """The metrics of one episode from its collection steps."""
    c = np.asarray(collected_at, dtype=int)
    found = int((c >= 0).sum())
    all_at = int(c.max()) if found == len(c) and len(c) else None
    return EpisodeMetrics(len(c), found, int(steps), all_at, task_efficiency(c, max_steps), float(episode_return),
                          tuple(int(x) for x in c))


def aggregate(episodes: list[EpisodeMetrics]) -> dict:
    """Mean and std over episodes of efficiency, found, steps and return, and the all-found rate."""
    if not episodes:
        raise ValueError("aggregate: no episodes")
    out = {}
    for key in ("efficiency", "found", "steps", "episode_return"):
        v = np.array([getattr(e, key) for e in episodes], dtype=float)
        out[key] = {"mean": float(v.mean()), "std": float(v.std())}
    out["all_found_rate"] = float(np.mean([e.all_found_at is not None for e in episodes]))
    out["episodes"] = len(episodes)
    return out
