"""Cost of each Hessian structure of the Laplace evidence against the number of parameters.

Run ``python benchmarks/bench_evidence.py`` (about a minute on a 2-core machine) or see ``--help``.

What is benchmarked: an end-to-end MLP policy class (:class:`wtfg.evidence.classes.EndToEnd`,
one tanh hidden layer of width ``H``, raw observations of the synthetic world/task process in,
the 2-D action out) on ``--n`` decisions, at parameters drawn at random. For each width and each
structure, the time of :func:`wtfg.evidence.curvature.curvature` (building ``C``) plus one
``logdet`` and one ``trace_inverse`` of ``s·C + α`` (what each evidence evaluation and
hyperparameter update needs; ``α = 10⁶`` keeps it positive definite at random parameters): the
best of ``--repeat`` runs. ``exact`` (reverse-over-reverse
``torch.func``) and ``ggn`` (full ``d × d``) are skipped above ``--max-exact`` / ``--max-dense``
parameters. Torch runs on one thread.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import torch

from wtfg.config import option


@dataclass
class BenchEvidenceConfig:
    """Options of the Hessian-structure benchmark."""

    widths: str = option("4,16,64,256,1024", "hidden widths of the MLP, comma-separated")
    n: int = option(200, "decisions in the dataset")
    repeat: int = option(3, "runs per cell; the best is shown")
    max_exact: int = option(2000, "largest d for the exact Hessian")
    max_dense: int = option(6000, "largest d for the full GGN")
    seed: int = option(0, "seed of the data and parameters")


def time_structure(policy, data, theta, structure: str, repeat: int) -> float:
    """Best wall time (s) of building one curvature and taking its log-determinant and trace."""
    from wtfg.evidence.curvature import curvature

    gidx = policy.layout(data).group_index()
    # at random parameters the exact Hessian is indefinite: a large α keeps s·C + α positive definite
    scale, alpha = torch.tensor(1.0, dtype=torch.float64), torch.tensor([1e6], dtype=torch.float64)
    best = float("inf")
    for i in range(repeat + 1):  # the first run warms torch.func up and is not counted
        start = time.perf_counter()
        c = curvature(policy, data, theta, structure)
        c.logdet(scale, alpha, gidx)
        c.trace_inverse(scale, alpha, gidx)
        if i:
            best = min(best, time.perf_counter() - start)
    return best


def main(argv: list[str] | None = None) -> None:
    """Print the table."""
    from wtfg.evidence.classes import EndToEnd
    from wtfg.evidence.synthetic import SyntheticWorldTask

    from wtfg.cli import add_config_arguments, config_from_args

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(parser, BenchEvidenceConfig)
    cfg = config_from_args(BenchEvidenceConfig, parser.parse_args(argv))
    torch.set_num_threads(1)
    data = SyntheticWorldTask().sample(cfg.n, seed=cfg.seed)
    structures = ("exact", "ggn", "kron", "diag")
    print(f"Hessian structures, end-to-end MLP on N={cfg.n} decisions (2 outputs); best of {cfg.repeat}; "
          "seconds per curvature + logdet + trace; torch on 1 thread; shared 2-core machine, expect ±30 %")
    print(f"{'width':>6} {'d':>8} " + " ".join(f"{s:>9}" for s in structures))
    for width in (int(w) for w in cfg.widths.split(",")):
        policy = EndToEnd(hidden=(width,))
        d = policy.layout(data).dim
        theta = 0.3 * torch.randn(d, generator=torch.Generator().manual_seed(cfg.seed), dtype=torch.float64)
        cells = []
        for s in structures:
            limit = {"exact": cfg.max_exact, "ggn": cfg.max_dense}.get(s)
            skip = limit is not None and d > limit
            cells.append("—" if skip else f"{time_structure(policy, data, theta, s, cfg.repeat):.4f}")
        print(f"{width:>6} {d:>8} " + " ".join(f"{c:>9}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
