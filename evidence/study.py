"""Comparing policy classes on one dataset, and evidence against dataset size.

The thin layer between data and reports: a :class:`~wtfg.evidence.dataset.PolicyDataset` and
policy classes in, an :class:`~wtfg.evidence.report.EvidenceTable` (or an :class:`EvidenceCurve`
over nested prefixes of the data) out. Task data only has to be turned into a dataset.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from tqdm import tqdm
from wtfg.evidence.classes import EndToEnd, PolicyClass, StructureOnly, WorldTask
from wtfg.evidence.dataset import PolicyDataset
from wtfg.evidence.laplace import LaplaceConfig, fit_laplace
from wtfg.evidence.report import EvidenceRatio, EvidenceTable, evidence_ratio, write_text_atomic


def standard_classes(form: str = "continuous", e2e_hidden: Sequence[int] = (16,)) -> list[PolicyClass]:
    """The classes of the paper's comparison, plus two mismatched factorisations.

    ``structure-only``; ``world/task`` (the modulator reads the task context); ``world/task[raw]``
    (it reads the raw observations: world state leaks into the task factor); ``world/task[none]``
    (a constant modulator: the task factor ignores the context); ``end-to-end`` (an MLP from raw).
    """
    return [StructureOnly(form), WorldTask(form, "context", name="world/task"), WorldTask(form, "raw"),
            WorldTask(form, "none"), EndToEnd(form, hidden=e2e_hidden)]


def compare(classes: Sequence[PolicyClass], data: PolicyDataset, config: LaplaceConfig | None = None,
            structures: dict[str, str] | None = None) -> EvidenceTable:
    """Laplace evidence of every class on ``data``; ``structures`` overrides the structure per class name."""
    config = config or LaplaceConfig()
    reports = []
    for policy in classes:
        cfg = config if not structures or policy.name not in structures else replace(
            config, structure=structures[policy.name])
        reports.append(fit_laplace(policy, data, cfg).report)
    return EvidenceTable(reports)


@dataclass
class EvidenceCurve:
    """Evidence tables at growing dataset sizes (nested prefixes of one dataset)."""

    sizes: list[int]
    tables: list[EvidenceTable]

    @property
    def names(self) -> list[str]:
        """The class names, in the order of the first table."""
        return [r.name for r in self.tables[0].reports]

    def log_evidence(self, name: str) -> list[float]:
        """``log P(D_n | M)`` of class ``name`` at every size."""
        return [t[name].log_evidence for t in self.tables]

    def ratios(self, numerator: str, denominator: str) -> list[EvidenceRatio]:
        """The eq. ``evidence_ratio`` decomposition of ``numerator`` over ``denominator`` at every size."""
        return [evidence_ratio(t[numerator], t[denominator]) for t in self.tables]

    def winners(self) -> list[str]:
        """The class with the highest evidence at every size."""
        return [t.ranking()[0] for t in self.tables]

    def crossover(self, name: str) -> int | None:
        """The smallest size from which ``name`` ranks first at all larger ones (``None``: not first at the largest)."""
        winners = self.winners()
        if winners[-1] != name:
            return None
        i = len(winners) - 1
        while i > 0 and winners[i - 1] == name:
            i -= 1
        return self.sizes[i]

    def to_dict(self) -> dict:
        """``{"sizes", "winners", "log_evidence": {name: [...]}, "tables": [...]}``."""
        return {"sizes": self.sizes, "winners": self.winners(),
                "log_evidence": {n: self.log_evidence(n) for n in self.names},
                "tables": [t.to_dict() for t in self.tables]}

    def to_markdown(self) -> str:
        """Log evidence of every class (rows) at every size (columns), the winner last."""
        head = "| class | " + " | ".join(f"N={n}" for n in self.sizes) + " |"
        lines = [head, "|---|" + "---:|" * len(self.sizes)]
        for name in self.names:
            lines.append(f"| {name} | " + " | ".join(f"{v:.1f}" for v in self.log_evidence(name)) + " |")
        lines.append("| **first** | " + " | ".join(self.winners()) + " |")
        return "\n".join(lines) + "\n"

    def write(self, out_dir, stem: str = "evidence_curve") -> tuple[Path, Path]:
        """Write ``{stem}.json`` and ``{stem}.md`` into ``out_dir``; returns both paths."""
        out = Path(out_dir)
        write_text_atomic(out / f"{stem}.json", json.dumps(self.to_dict(), indent=2))
        write_text_atomic(out / f"{stem}.md", self.to_markdown())
        return out / f"{stem}.json", out / f"{stem}.md"


def evidence_curve(classes: Sequence[PolicyClass], data: PolicyDataset, sizes: Sequence[int],
                   config: LaplaceConfig | None = None, structures: dict[str, str] | None = None,
                   progress: bool = True) -> EvidenceCurve:
    """:func:`compare` on the first ``n`` rows of ``data`` for each ``n`` in ``sizes`` (increasing)."""
    sizes = [int(n) for n in sizes]
    if sorted(sizes) != sizes or len(set(sizes)) != len(sizes):
        raise ValueError(f"sizes must be strictly increasing, got {sizes}")
    tables = [compare(classes, data.head(n), config, structures)
              for n in tqdm(sizes, desc="evidence vs N", disable=not progress)]
    return EvidenceCurve(sizes, tables)
