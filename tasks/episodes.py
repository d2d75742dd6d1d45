"""What the 2-D tasks' ``wtfg run`` commands share: the summary of a batch of episodes and its file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def episodes_summary(task: str, policy: str, options: dict, seed: int, traces, aggregate, wall: float) -> dict:
    """``summary.json``'s content for episodes ``seed, seed + 1, …``.

    Each trace has ``metrics`` (with ``steps`` and ``as_dict()``) and ``step_seconds``; ``aggregate``
    is the task's mean/std over a list of metrics.
    """
    steps = sum(t.metrics.steps for t in traces)
    return {
        "task": task, "policy": policy, "options": options,
        "episodes": [dict(seed=seed + k, **t.metrics.as_dict()) for k, t in enumerate(traces)],
        "aggregate": aggregate([t.metrics for t in traces]),
        "env_steps_per_s": steps / wall if wall > 0 else float("nan"),
        "graph_step_ms_median": 1e3 * float(np.median(np.concatenate([t.step_seconds for t in traces]))),
        "wall_s": wall,
    }


def write_summary(out: Path, summary: dict) -> None:
    """``out/summary.json``, written atomically."""
    tmp = Path(out) / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    tmp.replace(Path(out) / "summary.json")
