"""The pressure-plate metrics (paper fig. 3): mean stage fraction reached, success, episode length."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from wtfg.tasks.pressure_plate.stage import STAGES


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode's outcome.

    Attributes:
        robots: the number of ground robots ``N``.
        stage: the stage reached, 0 to 3 (:class:`wtfg.tasks.pressure_plate.stage.StageMachine`).
        stage_fraction: stages completed / 3: the stage machine's ``stage / 3``, and 1 for a
            success. The machine follows D.3's intended order (the last robot in the left room
            crosses while a right-plate holder keeps the door open *after* a left-plate holder
            let everyone else through); a team that gets everyone across another way (e.g. a
            right-plate holder lets every left robot through at once) completes the mission
            without the machine leaving stage 0, and the mission is what the metric measures.
        success: whether all robots were in the goal zone at once (the episode terminated).
        steps: the episode length [steps].
        stage_steps: the step at which stages 1, 2, 3 were entered (-1: never).
        episode_return: the team reward summed over the episode.
    """

    robots: int
    stage: int
    stage_fraction: float
    success: bool
    steps: int
    stage_steps: tuple[int, ...]
    episode_return: float

    def as_dict(self) -> dict:
        """The fields as a JSON-ready dict."""
        return asdict(self)


def episode_metrics(robots: int, stage: int, stage_steps, success: bool, steps: int,
                    episode_return: float) -> EpisodeMetrics:
    """The metrics of one episode."""
    if not 0 <= stage <= STAGES:
        raise ValueError(f"stage must lie in 0..{STAGES}, got {stage}")
    return EpisodeMetrics(int(robots), int(stage), 1.0 if success else stage / STAGES, bool(success), int(steps),
                          tuple(int(s) for s in stage_steps), float(episode_return))


def aggregate(episodes: list[EpisodeMetrics]) -> dict:
    """Mean and std over episodes of the stage fraction, steps and return; the success rate; stage counts."""
    if not episodes:
        raise ValueError("aggregate: no episodes")
    out = {}
    for key in ("stage_fraction", "steps", "episode_return"):
        v = np.array([getattr(e, key) for e in episodes], dtype=float)
        out[key] = {"mean": float(v.mean()), "std": float(v.std())}
    out["success_rate"] = float(np.mean([e.success for e in episodes]))
    out["stage_counts"] = [int(sum(e.stage == s for e in episodes)) for s in range(STAGES + 1)]
    out["episodes"] = len(episodes)
    return out
