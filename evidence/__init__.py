"""Laplace-approximate Bayesian model evidence of policy classes (imported as ``wtfg.evidence``).

The paper's section 3 argues that the world/task factorisation maximises Bayesian evidence among
tractable factorisations of a policy. This package puts numbers on that claim:

* :mod:`~wtfg.evidence.dataset` — :class:`PolicyDataset`, the (context, gradient paths, action or
  choice) rows a class explains;
* :mod:`~wtfg.evidence.classes` — policy classes as likelihoods: :class:`StructureOnly`,
  :class:`WorldTask` (continuous admissible law or discrete selector; its modulator may read the
  task context, the raw observations or nothing), :class:`EndToEnd`, :class:`LinearContext`;
* :mod:`~wtfg.evidence.laplace` — :func:`fit_laplace`: MAP, curvature (:mod:`~wtfg.evidence.curvature`:
  exact, GGN, Kronecker-factored, diagonal), evidence-optimal prior precisions and noise;
* :mod:`~wtfg.evidence.report` — :class:`EvidenceReport` (log evidence, best fit, Occam factor, prior
  and posterior volumes), :func:`evidence_ratio` (eq. ``evidence_ratio``), :class:`EvidenceTable`
  (JSON + Markdown);
* :mod:`~wtfg.evidence.study` — :func:`compare` and :func:`evidence_curve` (evidence vs dataset size);
* :mod:`~wtfg.evidence.synthetic` — :class:`SyntheticWorldTask`, a process with known world/task structure;
* :mod:`~wtfg.evidence.reference` — closed forms and quadrature to check the approximation against;
* at the policies' own scale: :mod:`~wtfg.evidence.networks` (:class:`NetworkClass`, any torch
  module as a likelihood with K-FAC curvature; :class:`ModulatorClass`, the trained B.1 modulator;
  :class:`EndToEndClass`, the shipped end-to-end encoders), :mod:`~wtfg.evidence.decisions`
  (:func:`record_decisions` through a task's own graph: expert, AICON, a shipped or a known policy)
  and :mod:`~wtfg.evidence.scale` (:func:`task_scale_classes`, :func:`evidence_study`,
  :func:`known_policy_check`).

>>> from wtfg.evidence import SyntheticWorldTask, compare, StructureOnly, WorldTask
>>> data = SyntheticWorldTask().sample(60, seed=0)
>>> table = compare([StructureOnly(), WorldTask(name="world/task")], data)
>>> table.ranking()
['world/task', 'structure-only']
"""

from wtfg.evidence.classes import EndToEnd, LinearContext, PolicyClass, StructureOnly, WorldTask
from wtfg.evidence.curvature import STRUCTURES, LaplaceError
from wtfg.evidence.dataset import DatasetError, PolicyDataset
from wtfg.evidence.decisions import Decisions, record_decisions
from wtfg.evidence.laplace import LaplaceConfig, LaplaceFit, fit_laplace, laplace_evidence
from wtfg.evidence.networks import ArmSelectorClass, EndToEndClass, ModulatorClass, NetworkClass
from wtfg.evidence.report import EvidenceRatio, EvidenceReport, EvidenceTable, evidence_ratio
from wtfg.evidence.scale import EvidenceStudy, evidence_study, known_policy_check, task_scale_classes
from wtfg.evidence.study import EvidenceCurve, compare, evidence_curve, standard_classes
from wtfg.evidence.synthetic import SyntheticConfig, SyntheticWorldTask

__all__ = [
    "STRUCTURES", "DatasetError", "Decisions", "EndToEnd", "EndToEndClass", "EvidenceCurve", "EvidenceStudy",
    "ArmSelectorClass", "ModulatorClass", "NetworkClass", "evidence_study", "known_policy_check", "record_decisions",
    "task_scale_classes", "EvidenceRatio", "EvidenceReport", "EvidenceTable",
    "LaplaceConfig", "LaplaceError", "LaplaceFit", "LinearContext", "PolicyClass", "PolicyDataset", "StructureOnly",
    "SyntheticConfig", "SyntheticWorldTask", "WorldTask", "compare", "evidence_curve", "evidence_ratio",
    "fit_laplace", "laplace_evidence", "standard_classes",
]
