"""Evidence at the policies' own scale: the paper's three classes on decisions recorded through a task's graph.

* :func:`task_scale_classes` — **structure-only** (AICON's steepest path with its sharpness ``β``),
  **world/task** (the task's B.1 modulator, :class:`~wtfg.evidence.networks.ModulatorClass`),
  **end-to-end** (the shipped encoders on the raw window, :class:`~wtfg.evidence.networks.EndToEndClass`),
  and, with ``reference=True``, the small closed-form family of :func:`wtfg.evidence.study.standard_classes`
  under ``ref:`` names.
* :func:`evidence_study` — the evidence of those classes against the number of decisions for one
  kind of data (expert demonstrations, a shipped policy's rollouts, AICON's rollouts), with the
  crossover and a bootstrap interval over whole episodes on the log-evidence gap.
* :func:`known_policy_check` — the check that can fail: decisions of a modulator with fixed weights
  acting through the task's own graph must be explained best by world/task, those of an
  end-to-end network with fixed weights by end-to-end, from some number of decisions on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from wtfg.evidence.classes import PolicyClass, StructureOnly
from wtfg.evidence.decisions import (
    Decisions,
    ModulatorBehaviour,
    NetworkBehaviour,
    record_decisions,
    standardise_windows,
)
from wtfg.evidence.laplace import LaplaceConfig
from wtfg.evidence.networks import EndToEndClass, ModulatorClass
from wtfg.evidence.study import EvidenceCurve, compare, evidence_curve, standard_classes

NETWORK_FIT = LaplaceConfig(max_iter=100, refit_iter=30, hyper_steps=16)
"""The fit of the task-scale classes: a first L-BFGS run of 100 iterations, then 16 alternations of the prior
precisions with re-fits of 30 iterations from the previous mode, the best state by evidence kept. The
alternation converges slowly on the networks: on the 591 decisions of the known world/task policy (search)
end-to-end[mlp] scores -389.6 after 8 alternations and -347.1 after 16 (300-iteration fits 8 times: -352.6,
4x the iterations); about 60 s for world/task (d = 176k) and 85 s for end-to-end (129k) there, 2 threads."""


def task_scale_classes(make_modulator: Callable, end_to_end: Sequence[str] = ("mlp",), *, window: int | None = None,
                       reference: bool = False) -> list[PolicyClass]:
    """The classes of the paper's comparison at the task's scale (module docstring)."""
    classes: list[PolicyClass] = [StructureOnly("selector"), ModulatorClass(make_modulator, name="world/task")]
    classes += [EndToEndClass(kind, window=window) for kind in end_to_end]
    if reference:
        for c in standard_classes("selector"):
            if c.name != "structure-only":
                c.name = f"ref:{c.name}"
                classes.append(c)
    return classes


@dataclass
class EvidenceStudy:
    """One kind of data: the evidence curve, and bootstrap replicates of the full-size comparison."""

    data: str
    curve: EvidenceCurve
    replicates: list[dict[str, float]]

    def gap_interval(self, a: str, b: str, level: float = 0.9) -> tuple[float, float, float]:
        """``log P(D|a) - log P(D|b)`` at the full size and its bootstrap percentile interval."""
        full = self.curve.tables[-1]
        gap = full[a].log_evidence - full[b].log_evidence
        if not self.replicates:
            return gap, float("nan"), float("nan")
        gaps = np.array([r[a] - r[b] for r in self.replicates])
        lo, hi = np.quantile(gaps, [(1 - level) / 2, (1 + level) / 2])
        return gap, float(lo), float(hi)

    def to_markdown(self) -> str:
        t = self.curve.tables[-1]
        lines = [f"### {self.data} ({t.reports[0].n} decisions)", "",
                 "| class | d | log evidence | fit ℓ* | log Occam | log posterior volume | log prior volume | γ |",
                 "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for r in sorted(t.reports, key=lambda r: -r.log_evidence):
            lines.append(f"| {r.name} | {r.d} | {r.log_evidence:.1f} | {r.log_likelihood:.1f} | {r.log_occam:.1f} | "
                         f"{r.log_posterior_volume:.1f} | {r.log_prior_volume:.1f} | {r.effective_parameters:.1f} |")
        lines += ["", self.curve.to_markdown()]
        first = t.ranking()[0]
        lines.append(f"first at N = {t.reports[0].n}: **{first}** (from N = {self.curve.crossover(first)} on)")
        for other in t.ranking()[1:]:
            gap, lo, hi = self.gap_interval(first, other)
            interval = (f" (bootstrap 90 %: [{lo:.1f}, {hi:.1f}], {len(self.replicates)} replicates over episodes)"
                        if self.replicates else "")
            lines.append(f"- {first} − {other}: {gap:.1f} nats{interval}")
        return "\n".join(lines) + "\n"


def evidence_study(decisions: Decisions, classes: Sequence[PolicyClass], sizes: Sequence[int], *, data: str = "",
                   replicates: int = 0, config: LaplaceConfig | None = None, seed: int = 0,
                   progress: bool = False) -> EvidenceStudy:
    """Evidence of ``classes`` on the first ``n`` decisions for each ``n`` in ``sizes`` (the last: all of them),
    and on ``replicates`` bootstrap resamples of whole episodes."""
    config = config or NETWORK_FIT
    dataset = decisions.dataset()
    n = len(dataset)
    sizes = sorted({int(s) for s in sizes if s < n} | {n})
    curve = evidence_curve(classes, dataset, sizes, config, progress=progress)
    return EvidenceStudy(data or decisions.behaviour, curve,
                         bootstrap_replicates(decisions, classes, replicates, config=config, seed=seed))


def bootstrap_replicates(decisions: Decisions, classes: Sequence[PolicyClass], replicates: int, *,
                         config: LaplaceConfig | None = None, seed: int = 0) -> list[dict[str, float]]:
    """The log evidence of every class (``{name: value}``) on ``replicates`` resamples of whole episodes."""
    config = config or NETWORK_FIT
    reps = []
    for r in range(replicates):
        table = compare(classes, decisions.resample(1_000_003 * seed + r).dataset(), config)
        reps.append({rep.name: rep.log_evidence for rep in table.reports})
    return reps


def known_policy_check(env, make_modulator: Callable, seeds: Sequence[int], sizes: Sequence[int], *,
                       temperature: float = 0.1, end_to_end: str | EndToEndClass = "mlp", weights_seed: int = 5,
                       config: LaplaceConfig | None = None, progress: bool = False) -> dict[str, EvidenceStudy]:
    """Decisions of a known world/task policy (a fresh modulator, weights from ``weights_seed``, its choices
    sampled at ``temperature``) and of a known end-to-end one (the ``end_to_end`` scorer on the raw window,
    fixed weights), each played through ``env``'s own graph, scored by :func:`task_scale_classes`.

    ``end_to_end``: an encoder kind of the shipped baselines, or an :class:`EndToEndClass` (e.g. a narrower
    one for a quick check); the decisions keep its window.

    Returns ``{"world/task data": study, "end-to-end data": study}``; the check holds where each study's
    full-size winner is its generator's class.
    """
    classes = task_scale_classes(make_modulator, () if isinstance(end_to_end, EndToEndClass) else (end_to_end,))
    if isinstance(end_to_end, EndToEndClass):
        classes.append(end_to_end)
    window = classes[-1].window
    if weights_seed == classes[1].prior_seed:
        raise ValueError(f"weights_seed must differ from the classes' prior seed {classes[1].prior_seed}: the prior "
                         "would be centred on the generator's own weights")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(weights_seed)
        modulator = make_modulator()
    known = {"world/task data": ModulatorBehaviour(modulator, greedy=False, temperature=temperature,
                                                     seed=weights_seed)}
    # the end-to-end generator: the class's own network at its seeded initial weights
    probe = record_decisions(env, known["world/task data"], seeds[:1], window=window)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(weights_seed)
        scorer = classes[-1].build(probe.dataset()).double()
    known["end-to-end data"] = NetworkBehaviour(_Standardised(scorer, probe), paths=probe.dataset().n_paths,
                                                greedy=False, temperature=temperature, seed=weights_seed)
    out = {}
    for name, behaviour in known.items():
        decisions = record_decisions(env, behaviour, seeds, window=window, progress=progress)
        out[name] = evidence_study(decisions, classes, sizes, data=name, config=config, progress=progress)
    return out


class _Standardised(torch.nn.Module):
    """A scorer that reads raw windows as the classes do: standardised with a probe recording's statistics."""

    def __init__(self, scorer, probe: Decisions):
        super().__init__()
        mean, std = probe.raw_statistics()
        self.scorer, self.window = scorer, probe.window
        self.mean, self.std = torch.as_tensor(mean), torch.as_tensor(std)

    def forward(self, data):
        scaled = standardise_windows(data.raw.view(len(data), self.window, -1), self.mean, self.std)
        return self.scorer(dataclasses.replace(data, raw=scaled.reshape(len(data), -1)))
