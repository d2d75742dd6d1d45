"""Evidence next to the task runs (``wtfg evidence TASK --data DIR``): task recordings as :class:`PolicyDataset`.

A reader turns what a task's ``wtfg demos`` command wrote into decisions to explain:

* ``search`` (``demos.npz`` of ``wtfg demos search``): one row per step where the TSP expert
  labels a target goal for the ground robot; the choice is that goal's index, the gradients the
  target goals' ``∇_a g_k`` (first two components), available where the goal is; the task
  context the robots' position estimates and the sensor-noise scalar; the raw observation the
  occupancy map estimate and both positions (what an end-to-end policy would read).

:func:`task_evidence` compares the standard classes (structure-only, world/task and its
mismatched variants, end-to-end) in their selector form, writes the table (JSON + Markdown) and
the evidence against dataset size (JSON, Markdown, PNG).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from wtfg.evidence.dataset import PolicyDataset


def search_dataset(data: str | Path, max_rows: int | None = None) -> PolicyDataset:
    """The expert's labelled decisions in ``data/demos.npz`` (``wtfg demos search``)."""
    path = Path(data) / "demos.npz"
    if not path.is_file():
        raise FileNotFoundError(f"no {path}: record demonstrations first with `wtfg demos search --out {data}`")
    d = np.load(path)
    keep = np.flatnonzero(d["ground_label"] >= 0)
    if max_rows is not None:
        keep = keep[:max_rows]
    if len(keep) == 0:
        raise ValueError(f"{path}: no step has a ground-robot label")
    t = lambda a: torch.as_tensor(np.asarray(a)[keep], dtype=torch.float64)  # noqa: E731
    context = torch.cat([t(d["ground"]), t(d["drone"]), t(d["sensor_noise"]).unsqueeze(1)], dim=1)
    raw = torch.cat([t(d["occupancy"]), t(d["ground"]), t(d["drone"])], dim=1)
    return PolicyDataset(context=context, choices=torch.as_tensor(d["ground_label"][keep]),
                         gradients=t(d["gradients"]), available=torch.as_tensor(d["available"][keep]), raw=raw)


READERS = {"search": search_dataset}


def task_evidence(task: str, data, out, *, sizes=None, max_rows: int | None = None) -> dict:
    """Evidence of the standard classes on a task's recordings; writes tables and a plot into ``out``."""
    from matplotlib.figure import Figure
    from wtfg.evidence.plots import plot_evidence_curve
    from wtfg.evidence.study import compare, evidence_curve, standard_classes

    if task not in READERS:
        raise ValueError(f"no evidence reader for task {task!r}; tasks with one: {', '.join(sorted(READERS))}")
    dataset = READERS[task](data, max_rows)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    classes = standard_classes("selector")
    table = compare(classes, dataset)
    table.write(out)
    n = len(dataset)
    sizes = sorted({s for s in (sizes or (10, 30, 100, 300, 1000)) if s < n} | {n})
    curve = evidence_curve(standard_classes("selector"), dataset, sizes)
    curve.write(out)
    fig = Figure(figsize=(5.5, 3.6))
    plot_evidence_curve(curve, ax=fig.add_subplot())
    fig.tight_layout()
    fig.savefig(out / "evidence_curve.png", dpi=130)
    return {"rows": n, "table": table, "curve": curve, "ranking": table.ranking()}
