"""The search task's evidence reader (``wtfg evidence search``): `wtfg demos search` recordings as decisions.

``search`` (``wtfg demos search``): one row per step where the TSP expert labels a target goal
  for the ground robot; the choice is that goal's index, the gradients the target goals' ``∇_a g_k``
  (first two components), available where the goal is; the task context the robots' position
  estimates and the sensor-noise scalar; the raw observation the occupancy map estimate and both
  positions (what an end-to-end policy would read).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from wtfg.evidence.dataset import PolicyDataset
from wtfg.evidence.tasks import load_demos, select_rows, selector_dataset


def search_dataset(data: str | Path, max_rows: int | None = None) -> PolicyDataset:
    """The search expert's labelled decisions in ``data/demos.npz`` (``wtfg demos search``; see the module
    docstring)."""
    path, d = load_demos(data, "search", ("ground_label", "gradients", "available", "ground", "drone", "sensor_noise",
                                     "occupancy"))
    keep = select_rows(d["ground_label"] >= 0, max_rows, path, "step has a ground-robot label")
    context = np.concatenate([d["ground"][keep], d["drone"][keep], d["sensor_noise"][keep, None]], axis=1)
    raw = np.concatenate([d["occupancy"][keep], d["ground"][keep], d["drone"][keep]], axis=1)
    return selector_dataset(context, d["ground_label"][keep], d["gradients"][keep], d["available"][keep], raw)
