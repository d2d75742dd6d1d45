"""Evidence next to the task runs (``wtfg evidence TASK --data DIR``): task recordings as :class:`PolicyDataset`.

A reader turns what a task's ``wtfg demos`` command wrote (``DIR/demos.npz``) into decisions to
explain. Every reader gives the selector form — a categorical choice among the gradient paths of
one robot (or arm) at one step — and, alike for the three tasks:

* the gradients are divided by one constant, the median norm of the available ones, so that the
  structure-only sharpness ``β`` is of order one (the selector classes read gradients only through
  ``β‖∇^p‖``, and with the evidence-optimal prior precision the evidence does not depend on that
  constant; without it the hyperparameter search starts 10⁵–10⁸ away from its optimum);
* the context and the raw observation are standardised column by column (zero mean, unit
  standard deviation over the rows kept; constant columns become zero), so that one prior
  precision per group suits every input.

Each task's reader lives with the task (its :attr:`wtfg.task.Task.evidence`) and is built from the
helpers here: :func:`load_demos`, :func:`select_rows`, :func:`standardise`,
:func:`unit_median_norm`, :func:`selector_dataset`.

:func:`task_evidence` compares the standard classes (structure-only, world/task and its
mismatched variants, end-to-end) in their selector form, writes the table (JSON + Markdown) and
the evidence against dataset size (JSON, Markdown, PNG).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from wtfg.evidence.dataset import PolicyDataset


def load_demos(data: str | Path, task: str, fields: tuple[str, ...]) -> tuple[Path, dict[str, np.ndarray]]:
    """The arrays of ``data/demos.npz``; clear errors for a missing file or a file of another task."""
    path = Path(data) / "demos.npz"
    if not path.is_file():
        raise FileNotFoundError(f"no {path}: record demonstrations first with `wtfg demos {task} --out {data}`")
    import zipfile

    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:  # empty, truncated or not an .npz
        raise ValueError(f"{path} is not a readable demonstration file ({type(err).__name__}: {err or 'empty'}); "
                         f"record it again with `wtfg demos {task} --out {data}`") from None
    if not arrays:
        raise ValueError(f"{path} holds no arrays; record it again with `wtfg demos {task} --out {data}`")
    missing = [k for k in fields if k not in arrays]
    if missing:
        raise ValueError(f"{path} lacks {missing}: not a `wtfg demos {task}` recording (or an older one); "
                         f"record it again with `wtfg demos {task} --out {data}`")
    return path, arrays


def select_rows(keep: np.ndarray, max_rows: int | None, path: Path, what: str) -> np.ndarray:
    keep = np.flatnonzero(keep)
    if max_rows is not None:
        keep = keep[:max_rows]
    if len(keep) == 0:
        raise ValueError(f"{path}: no {what}; record more (or longer) episodes")
    return keep


def standardise(x: np.ndarray) -> np.ndarray:
    """Columns of ``x`` ``(N, F)`` shifted to zero mean and scaled to unit standard deviation (constant ones to 0)."""
    x = np.asarray(x, dtype=float)
    std = x.std(axis=0)
    return (x - x.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)


def unit_median_norm(gradients: np.ndarray, available: np.ndarray) -> np.ndarray:
    """``gradients`` ``(N, P, A)`` divided by the median norm of the available nonzero ones (unchanged if none)."""
    norms = np.linalg.norm(gradients, axis=2)[available]
    norms = norms[norms > 0]
    return gradients / np.median(norms) if len(norms) else gradients


def selector_dataset(context, choices, gradients, available, raw) -> PolicyDataset:
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    available = np.asarray(available, dtype=bool)
    return PolicyDataset(context=t(standardise(context)),
                         choices=torch.as_tensor(np.asarray(choices), dtype=torch.int64),
                         gradients=t(unit_median_norm(np.asarray(gradients, dtype=float), available)),
                         available=torch.as_tensor(available), raw=t(standardise(raw)))


def task_evidence(dataset: PolicyDataset, out, *, sizes=None) -> dict:
    """Evidence of the standard classes on a task's recorded decisions; writes tables and a plot into ``out``."""
    from matplotlib.figure import Figure
    from wtfg.evidence.plots import plot_evidence_curve
    from wtfg.evidence.study import evidence_curve, standard_classes

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = len(dataset)
    sizes = sorted({s for s in (sizes or (10, 30, 100, 300, 1000)) if s < n} | {n})
    curve = evidence_curve(standard_classes("selector"), dataset, sizes)
    table = curve.tables[-1]  # the curve ends at all n rows: its last table is the full comparison
    table.write(out)
    curve.write(out)
    fig = Figure(figsize=(5.5, 3.6))
    plot_evidence_curve(curve, ax=fig.add_subplot())
    fig.tight_layout()
    fig.savefig(out / "evidence_curve.png", dpi=130)
    return {"rows": n, "table": table, "curve": curve, "ranking": table.ranking()}
