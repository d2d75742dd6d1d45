"""Evidence reports: the Laplace evidence term by term, the eq. ``evidence_ratio`` decomposition, JSON, Markdown.

For a class with ``d`` parameters, MAP ``θ*``, Gaussian prior ``N(θ₀, diag(α)⁻¹)`` and posterior
precision ``H`` (:mod:`wtfg.evidence.curvature`), eq. ``occam_approx`` reads

    log P(D|M) ≈ ℓ* + log V_post - log V_θ,   ℓ* = log P(D|θ*, M),
    log V_post = log((2π)^{d/2} |Σ_θ|^{1/2}),   Σ_θ = H⁻¹,

with the prior volume ``V_θ = 1 / P(θ*|M)`` — the volume of the flat prior that has the Gaussian
prior's density at the mode: ``log V_θ = Σ_g [d_g/2 log(2π/α_g) + α_g/2 ‖θ*_g - θ₀_g‖²]`` summed
over prior groups, so ``V_θ = V_world · V_task`` when the groups are ``world`` and ``task`` (an
analytical world with nothing learned has ``V_world = 1``). The log Occam factor is
``log V_post - log V_θ``. These terms add up to the log evidence exactly, by construction.

Between two classes ``a`` and ``b`` (:func:`evidence_ratio`):

    log P(D|M_a)/P(D|M_b) = log(V_b/V_a) + [ℓ*_a - ℓ*_b] + log(V_post,a / V_post,b)
                            (prior volume)   (fit)          (posterior volume),

eq. ``evidence_ratio`` being the first two terms (the paper's ``≈`` drops the third).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class EvidenceReport:
    """The Laplace evidence of one policy class on one dataset, term by term (natural logs).

    ``effective_parameters`` is MacKay's ``γ = Σ_i (1 - α_i [H⁻¹]_ii)``, the number of parameters the
    data determine; ``γ`` close to the number of Gaussian targets means the class interpolates the
    data (its noise estimate collapses) and its Laplace evidence is not to be trusted.
    """

    name: str
    likelihood: str
    structure: str
    n: int
    d: int
    log_evidence: float
    log_likelihood: float
    log_occam: float
    log_prior_volume: float
    log_posterior_volume: float
    log_prior_volume_by_group: dict[str, float] = field(default_factory=dict)
    parameters_by_group: dict[str, int] = field(default_factory=dict)
    prior_precision: dict[str, float] = field(default_factory=dict)
    noise: float | None = None
    converged: bool = True
    hyper_steps: int = 0
    effective_parameters: float | None = None

    def check(self, tol: float = 1e-8) -> None:
        """Raise ``ValueError`` if the terms do not add up or any is not finite."""
        terms = (self.log_evidence, self.log_likelihood, self.log_occam, self.log_prior_volume,
                 self.log_posterior_volume)
        if not all(math.isfinite(t) for t in terms):
            raise ValueError(f"{self.name}: non-finite evidence terms {terms}")
        scale = 1.0 + abs(self.log_evidence)
        if abs(self.log_occam - (self.log_posterior_volume - self.log_prior_volume)) > tol * scale or \
                abs(self.log_evidence - (self.log_likelihood + self.log_occam)) > tol * scale:
            raise ValueError(f"{self.name}: evidence terms do not add up")

    def to_dict(self) -> dict:
        """A JSON-ready dictionary of every field."""
        return asdict(self)


@dataclass(frozen=True)
class EvidenceRatio:
    """``log P(D|M_a) - log P(D|M_b)`` and its three terms (see the module docstring)."""

    numerator: str
    denominator: str
    log_ratio: float
    prior_volume: float
    fit: float
    posterior_volume: float

    @property
    def terms_sum(self) -> float:
        """``prior_volume + fit + posterior_volume`` (equals :attr:`log_ratio`)."""
        return self.prior_volume + self.fit + self.posterior_volume

    @property
    def paper_approximation(self) -> float:
        """Eq. ``evidence_ratio``'s right-hand side: ``log(V_b / V_a) + [ℓ*_a - ℓ*_b]``."""
        return self.prior_volume + self.fit

    def to_dict(self) -> dict:
        """A JSON-ready dictionary (with the sum and the paper's approximation)."""
        return {**asdict(self), "terms_sum": self.terms_sum, "paper_approximation": self.paper_approximation}


def evidence_ratio(a: EvidenceReport, b: EvidenceReport) -> EvidenceRatio:
    """The decomposition of ``log P(D|M_a)/P(D|M_b)`` (eq. ``evidence_ratio`` plus the posterior-volume term)."""
    if a.n != b.n:
        raise ValueError(f"evidence ratios compare classes on the same data: {a.name} has N={a.n}, {b.name} N={b.n}")
    return EvidenceRatio(numerator=a.name, denominator=b.name, log_ratio=a.log_evidence - b.log_evidence,
                         prior_volume=b.log_prior_volume - a.log_prior_volume,
                         fit=a.log_likelihood - b.log_likelihood,
                         posterior_volume=a.log_posterior_volume - b.log_posterior_volume)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (never a half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class EvidenceTable:
    """The reports of several classes on one dataset, ranked by log evidence."""

    def __init__(self, reports: Sequence[EvidenceReport]):
        if not reports:
            raise ValueError("an evidence table needs at least one report")
        if len({r.n for r in reports}) != 1:
            raise ValueError("an evidence table compares classes on one dataset: the reports' N differ")
        self.reports = tuple(reports)

    def __getitem__(self, name: str) -> EvidenceReport:
        for r in self.reports:
            if r.name == name:
                return r
        raise KeyError(f"no class {name!r} in this table; it has {[r.name for r in self.reports]}")

    def ranking(self) -> list[str]:
        """Class names, highest log evidence first."""
        return [r.name for r in sorted(self.reports, key=lambda r: -r.log_evidence)]

    def ratios(self, reference: str) -> list[EvidenceRatio]:
        """Every other class against ``reference`` (numerator ``reference``)."""
        ref = self[reference]
        return [evidence_ratio(ref, r) for r in self.reports if r.name != reference]

    def to_dict(self, reference: str | None = None) -> dict:
        """``{"reports", "ranking", "reference", "ratios"}``; ratios against ``reference`` (default: the best class)."""
        reference = reference or self.ranking()[0]
        return {"reports": [r.to_dict() for r in self.reports], "ranking": self.ranking(), "reference": reference,
                "ratios": [x.to_dict() for x in self.ratios(reference)]}

    def to_markdown(self, reference: str | None = None) -> str:
        """Two Markdown tables: the terms of every class, and the ratio decomposition against ``reference``."""
        reference = reference or self.ranking()[0]
        lines = ["| class | N | d | structure | log evidence | ℓ* (fit) | log Occam | log V_prior | log V_post "
                 "| α | σ | γ | converged |", "|---|---:|---:|---|---:|---:|---:|---:|---:|---|---:|---:|---|"]
        for name in self.ranking():
            r = self[name]
            alpha = ", ".join(f"{g}={v:.3g}" for g, v in r.prior_precision.items())
            noise = "" if r.noise is None else f"{r.noise:.4g}"
            gamma = "" if r.effective_parameters is None else f"{r.effective_parameters:.1f}"
            lines.append(f"| {r.name} | {r.n} | {r.d} | {r.structure} | {r.log_evidence:.2f} | {r.log_likelihood:.2f} "
                         f"| {r.log_occam:.2f} | {r.log_prior_volume:.2f} | {r.log_posterior_volume:.2f} | {alpha} "
                         f"| {noise} | {gamma} | {'yes' if r.converged else 'no'} |")
        lines += ["", f"log P(D|{reference}) - log P(D|other) = prior volume + fit + posterior volume:", "",
                  "| other | log ratio | log V_other/V_ref | ℓ*_ref - ℓ*_other | log V_post ratio "
                  "| eq. evidence_ratio |",
                  "|---|---:|---:|---:|---:|---:|"]
        for x in self.ratios(reference):
            lines.append(f"| {x.denominator} | {x.log_ratio:.2f} | {x.prior_volume:.2f} | {x.fit:.2f} "
                         f"| {x.posterior_volume:.2f} | {x.paper_approximation:.2f} |")
        return "\n".join(lines) + "\n"

    def write(self, out_dir: str | os.PathLike, stem: str = "evidence",
              reference: str | None = None) -> tuple[Path, Path]:
        """Write ``{stem}.json`` and ``{stem}.md`` into ``out_dir`` (atomically); returns both paths."""
        out = Path(out_dir)
        json_path, md_path = out / f"{stem}.json", out / f"{stem}.md"
        write_text_atomic(json_path, json.dumps(self.to_dict(reference), indent=2))
        write_text_atomic(md_path, self.to_markdown(reference))
        return json_path, md_path
