"""Plots of evidence studies (matplotlib is imported when a plot is drawn)."""

from __future__ import annotations

from wtfg.evidence.study import EvidenceCurve


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(6, 4))
    return ax


def plot_evidence_curve(curve: EvidenceCurve, ax=None, per_datum: bool = True):
    """Log evidence (per decision when ``per_datum``) of every class against the dataset size; returns the axes."""
    ax = _axes(ax)
    for name in curve.names:
        values = curve.log_evidence(name)
        if per_datum:
            values = [v / n for v, n in zip(values, curve.sizes)]
        ax.plot(curve.sizes, values, marker="o", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("dataset size N")
    ax.set_ylabel("log evidence / N" if per_datum else "log evidence")
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    return ax


def plot_ratio_terms(curve: EvidenceCurve, numerator: str, denominator: str, ax=None):
    """The eq. ``evidence_ratio`` terms of ``numerator`` over ``denominator`` against N; returns the axes."""
    ax = _axes(ax)
    ratios = curve.ratios(numerator, denominator)
    for label, values in (("log evidence ratio", [r.log_ratio for r in ratios]),
                          ("prior volume log V_b/V_a", [r.prior_volume for r in ratios]),
                          ("fit ℓ*_a - ℓ*_b", [r.fit for r in ratios]),
                          ("posterior volume", [r.posterior_volume for r in ratios])):
        ax.plot(curve.sizes, values, marker="o", label=label)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("dataset size N")
    ax.set_ylabel("nats")
    ax.set_title(f"{numerator} over {denominator}")
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    return ax
