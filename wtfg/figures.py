"""``wtfg figures DIR``: the paper's result panels from evaluation tables, as PNG and PDF, and a results page.

``DIR`` holds evaluation outputs (``summary.csv`` + ``evaluation.json`` as :func:`wtfg.evaluation.evaluate`
writes them, in ``DIR`` itself or in subfolders, one per task) and, anywhere below it, training
curves (``curve.csv`` from :func:`wtfg.training.train`). Panels (fig. ``main_performance``):

* **b** performance against the baselines: the task's main metric per method, in distribution,
  with 95 % confidence intervals over seeds;
* **c** training curves: mean episode return against environment steps;
* **d** generalisation: the metric against each generalisation sweep's value, the training range
  shaded;
* **e** out of distribution: the metric per OOD condition value and method.

``results.md`` gathers the tables and links the figures.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from matplotlib.figure import Figure

from wtfg.evaluation import IN_DISTRIBUTION
from wtfg.outdir import prepare


def _read(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def find_evaluations(root: Path) -> list[tuple[dict, list[dict]]]:
    """``(evaluation.json, summary rows)`` of every evaluation under ``root``."""
    found = []
    for meta in sorted(Path(root).rglob("evaluation.json")):
        summary = meta.with_name("summary.csv")
        if summary.exists():
            found.append((json.loads(meta.read_text()), _read(summary)))
    return found


def _save(fig: Figure, out: Path, name: str) -> list[Path]:
    fig.tight_layout()
    paths = [out / f"{name}.png", out / f"{name}.pdf"]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    return paths


METHOD_ORDER = ("rl", "ld", "aicon", "max-grad", "tsp-planner", "expert", "knn", "tsp-optimum", "seen-oracle",
                "mlp", "rnn", "mamba", "transformer")
"""How panels order methods: the task factors (ours), analytical, experts and privileged, end-to-end."""
_PALETTE = ("#1f77b4", "#17becf", "#2ca02c", "#bcbd22", "#8c564b", "#9467bd", "#e377c2", "#7f7f7f", "#c7c7c7",
            "#ff7f0e", "#d62728", "#ffbb78", "#ff9896")


def ordered(methods) -> list[str]:
    """``methods`` in :data:`METHOD_ORDER` (unknown ones after, as given), each once."""
    methods = list(dict.fromkeys(methods))
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}
    return sorted(methods, key=lambda m: (rank.get(m, len(rank)), methods.index(m)))


def method_colour(method: str) -> str:
    """One colour per method, the same on every panel and task."""
    if method in METHOD_ORDER:
        return _PALETTE[METHOD_ORDER.index(method)]
    return f"C{sum(map(ord, method)) % 10}"


def _interval(means, cis, bounded: bool):
    """``yerr`` for matplotlib: symmetric ``cis``, cut to ``[0, 1]`` where the metric is a rate or fraction."""
    lo = [c if not bounded else min(c, max(m, 0.0)) for m, c in zip(means, cis)]
    hi = [c if not bounded else min(c, max(1.0 - m, 0.0)) for m, c in zip(means, cis)]
    return [lo, hi]


def _bounded(rows: list[dict], metric: str) -> bool:
    means = [_f(r[f"{metric}_mean"]) for r in rows]
    return bool(means) and all(0.0 <= v <= 1.0 for v in means if v == v)


def _f(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def panel_performance(meta: dict, rows: list[dict], out: Path) -> list[Path]:
    m = meta["metric"]
    by = {r["method"]: r for r in rows if r["condition"] == IN_DISTRIBUTION}
    ind = [by[k] for k in ordered(by)]
    fig = Figure(figsize=(max(3.8, 1.6 + 0.8 * len(ind)), 3.6))
    ax = fig.add_subplot()
    x = list(range(len(ind)))
    means = [_f(r[f"{m}_mean"]) for r in ind]
    colours = [method_colour(r["method"]) for r in ind]
    ax.bar(x, means, yerr=_interval(means, [_f(r[f"{m}_ci95"]) for r in ind], _bounded(ind, m)), capsize=3,
           color=colours, edgecolor=colours, linewidth=1.5)  # the edge keeps a zero bar visible
    for xi, v in zip(x, means):
        ax.annotate(f"{v:.2f}", (xi, max(v, 0.0)), ha="center", va="bottom", fontsize=7, xytext=(0, 2),
                    textcoords="offset points")
    ax.axhline(0.0, color="0.3", linewidth=0.8)
    ax.set_xticks(x, [r["method"] for r in ind], rotation=30, ha="right")
    ax.set_ylabel(_metric_label(meta))
    ax.set_title(f"{meta['task']}: performance (95 % CI over seeds)", fontsize=9)
    ax.set_xlabel(_n(ind), fontsize=7)
    if _bounded(ind, m):
        ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.1)  # room for the labels above a bar at 1
    return _save(fig, out, f"{meta['task']}_b_performance")


def _metric_label(meta: dict) -> str:
    """The metric's name, with its definition when the evaluation recorded one."""
    m = meta["metric"]
    return f"{m}\n({meta['metric_help']})" if meta.get("metric_help") else m


def _n(rows: list[dict]) -> str:
    """"n = S seeds × E episodes" of a panel's rows (the range where they differ)."""
    seeds = sorted({int(_f(r["seeds"])) for r in rows if "seeds" in r})
    eps = sorted({int(_f(r["episodes"])) for r in rows if "episodes" in r})
    if not seeds:
        return ""
    span = lambda v: str(v[0]) if len(v) == 1 else f"{v[0]}–{v[-1]}"  # noqa: E731
    return f"n = {span(eps)} episodes over {span(seeds)} seed{'s' if seeds[-1] != 1 else ''} per bar"


def panel_sweep(meta: dict, rows: list[dict], sweep: dict, out: Path) -> list[Path]:
    m, cond = meta["metric"], sweep["condition"]
    sel = [r for r in rows if r["condition"] == cond]
    panel = "d" if sweep.get("kind", "generalisation") == "generalisation" else "e"
    if any(_f(r["value"]) != _f(r["value"]) for r in sel):  # named conditions: grouped bars
        return _panel_categorical(meta, sel, sweep, out, panel)
    fig = Figure(figsize=(4.6, 3.4))
    ax = fig.add_subplot()
    bounded = _bounded(sel, m)
    for method in ordered(r["method"] for r in sel):
        pts = sorted((_f(r["value"]), _f(r[f"{m}_mean"]), _f(r[f"{m}_ci95"])) for r in sel if r["method"] == method)
        xs, ys, es = zip(*pts)
        ax.errorbar(xs, ys, yerr=_interval(ys, es, bounded), marker="o", capsize=3, label=method,
                    color=method_colour(method))
    if sweep.get("training"):
        lo, hi = sweep["training"]
        pad = 0.1 if lo == hi else 0.0
        ax.axvspan(float(lo) - pad, float(hi) + pad, color="0.85", zorder=0, label="training range")
    ax.set(xlabel=sweep.get("label") or cond, ylabel=_metric_label(meta),
           title=f"{meta['task']}: {'generalisation' if panel == 'd' else 'out of distribution'}")
    ax.text(0.99, 0.02, _n(sel).replace(" per bar", " per point"), transform=ax.transAxes, ha="right",
            va="bottom", fontsize=7)
    ax.legend(fontsize=7)
    return _save(fig, out, f"{meta['task']}_{panel}_{cond}")


def _panel_categorical(meta: dict, sel: list[dict], sweep: dict, out: Path, panel: str) -> list[Path]:
    m, cond = meta["metric"], sweep["condition"]
    values = list(dict.fromkeys(r["value"] for r in sel))
    methods = ordered(r["method"] for r in sel)
    bounded = _bounded(sel, m)
    fig = Figure(figsize=(max(4.6, 1.5 + 0.9 * len(values)), 3.4))
    ax = fig.add_subplot()
    width = 0.8 / max(len(methods), 1)
    for k, method in enumerate(methods):
        by = {r["value"]: r for r in sel if r["method"] == method}
        xs = [i + k * width for i, v in enumerate(values) if v in by]
        means = [_f(by[v][f"{m}_mean"]) for v in values if v in by]
        colour = method_colour(method)
        ax.bar(xs, means, yerr=_interval(means, [_f(by[v][f"{m}_ci95"]) for v in values if v in by], bounded),
               width=width, capsize=2, label=method, color=colour, edgecolor=colour, linewidth=1.5)
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(values))], values, rotation=30, ha="right")
    ax.axhline(0.0, color="0.3", linewidth=0.8)
    ax.set(ylabel=_metric_label(meta))
    ax.set_title(f"{meta['task']}: {sweep.get('label') or cond}", fontsize=9)
    ax.set_xlabel(_n(sel), fontsize=7)
    ax.legend(fontsize=7)
    return _save(fig, out, f"{meta['task']}_{panel}_{cond}")


def _training_record(curve: Path) -> dict:
    meta = curve.with_name("training.json")
    try:
        return json.loads(meta.read_text()) if meta.exists() else {}
    except json.JSONDecodeError:
        return {}


def panel_training(curves: list[Path], root: Path, out: Path) -> list[Path]:
    """Panel c, one figure per task (from ``training.json`` beside each curve; ``training`` when unknown)."""
    by_task: dict[str, list[tuple[str, list[dict]]]] = {}
    for c in curves:
        rec = _training_record(c)
        label = f"{rec['method']} (seed {rec.get('seed', 0)})" if "method" in rec else str(c.parent.relative_to(root))
        if rec.get("init"):  # a fine-tuning run: its first point is the model it started from, not scratch
            label += f", from {Path(rec['init']).stem}"
        by_task.setdefault(rec.get("task", "training"), []).append((label, _read(c)))
    paths = []
    for task, runs in by_task.items():
        fig = Figure(figsize=(4.6, 3.2))
        ax = fig.add_subplot()
        for label, rows in runs:
            ax.plot([_f(r["frames"]) for r in rows], [_f(r["mean_return"]) for r in rows], "o-", ms=3, label=label)
        ax.set(xlabel="environment steps (team)", ylabel="mean episode return", title=f"{task}: training curves")
        ax.legend(fontsize=7)
        paths += _save(fig, out, f"{task}_c_training")
    return paths


def _markdown(rows: list[dict], metric: str) -> str:
    head = "| method | condition | value | seeds | episodes | " + f"{metric} (mean ± 95 % CI) |"
    lines = [head, "|" + "---|" * 6]
    for r in rows:
        lines.append(f"| {r['method']} | {r['condition']} | {r['value']} | {r['seeds']} | {r['episodes']} | "
                     f"{_f(r[f'{metric}_mean']):.3f} ± {_f(r[f'{metric}_ci95']):.3f} |")
    return "\n".join(lines)


def draw_figures(root: str | Path, out: str | Path | None = None) -> dict:
    """Draw every panel the tables under ``root`` allow into ``out`` (default ``root/figures``)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"no folder {root}: give the --out folder of `wtfg eval` (or `wtfg train`)")
    out = Path(out) if out else root / "figures"
    evaluations = find_evaluations(root)
    curves = sorted(p for p in root.rglob("curve.csv") if out not in p.parents)
    if not evaluations and not curves:
        raise ValueError(f"{root}: found neither evaluation tables (summary.csv + evaluation.json) nor curve.csv")
    prepare(out)
    figures, page = [], ["# Results", ""]
    for meta, rows in evaluations:
        figures += panel_performance(meta, rows, out)
        page += [f"## {meta['task']}", "", f"![performance]({figures[-2].name})", ""]
        for sweep in meta.get("sweeps", []):
            if any(r["condition"] == sweep["condition"] for r in rows):
                figures += panel_sweep(meta, rows, sweep, out)
                page += [f"![{sweep['condition']}]({figures[-2].name})", ""]
        page += [_markdown(rows, meta["metric"]), ""]
    if curves:
        drawn = panel_training(curves, root, out)
        figures += drawn
        page += ["## Training curves", ""] + [f"![training]({p.name})" for p in drawn if p.suffix == ".png"] + [""]
    (out / "results.md").write_text("\n".join(page))
    return {"figures": [str(p) for p in figures], "page": str(out / "results.md")}
