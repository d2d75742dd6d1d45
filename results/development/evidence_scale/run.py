"""Evidence at the policies' own scale on search, pressure plate and the handover (issue 24).

For each task records decisions through the task's own graph (seeds from 2,000,000 on, disjoint
from every training seed) and scores structure-only, world/task and end-to-end (the shipped MLP
encoder on the raw window) on each kind of data at growing numbers of decisions, with a bootstrap
over whole episodes at the full size:

* search and pressure plate (their modulator envs, the envs PPO trains the task factor on): six
  kinds — a known world/task policy and a known end-to-end policy (the sanity check), the expert,
  AICON, the shipped RL and LD task factors; world/task is the task's B.1 modulator (search's
  without the steepest-path prior);
* handover (its graph on robosuite, every 5th step kept): the same six kinds, the known policies sampling
  each arm's choice among the seven candidates and "stay" (``SampledSelectorPolicy``); world/task is the
  LD selector (per-arm MLP over the seven candidates and "stay"). Writes
``<task>/decisions/<kind>.npz``, ``<task>/<kind>.json`` and ``<task>/results.md``.

    python results/development/evidence_scale/run.py                       # every task, every kind
    python results/development/evidence_scale/run.py --tasks search --kinds expert aicon

Resumable: a kind whose ``<kind>.json`` exists is skipped (delete it to redo it; its decisions are
kept and reused).
"""

import argparse
import dataclasses
import json
import os
import time
import warnings
from pathlib import Path

import torch
from wtfg.evidence.decisions import (
    Decisions,
    ExpertBehaviour,
    ModulatorBehaviour,
    NetworkBehaviour,
    SteepestBehaviour,
    record_decisions,
)
from wtfg.evidence.report import write_text_atomic
from wtfg.evidence.scale import (
    NETWORK_FIT,
    _Standardised,
    bootstrap_replicates,
    evidence_study,
    task_scale_classes,
)

from wtfg.models import load_policy

OUT = Path(__file__).parent
SEED0 = 2_000_000
GENERATOR_SEED = 5  # the known generators' weights; the classes' priors use seed 0
DEFAULT_TEMPERATURE = 0.1  # of the known generators' softmax, where the task sets none
KINDS = ("world-task", "end-to-end", "expert", "aicon", "rl", "ld")
KNOWN = ("world-task", "end-to-end")  # the sanity check's generators: fixed weights, sampled


def search():
    from wtfg.tasks.search.env import SearchConfig
    from wtfg.tasks.search.modulated import SearchModulatorEnv, modulator

    return {"env": SearchModulatorEnv(targets=(2, 3, 4, 5), env=SearchConfig(max_steps=60)),
            "fresh": lambda: modulator(steepest_prior=None), "shipped": modulator, "episodes": 12,
            "title": "Search (2–5 targets, 60-step episodes)"}


def pressure_plate():
    from wtfg.tasks.pressure_plate.config import PressurePlateConfig
    from wtfg.tasks.pressure_plate.modulated import PressurePlateModulatorEnv, modulator

    # the known generators' temperature: a fresh pressure-plate modulator's logits spread less than search's; at
    # 0.1 its choices keep 0.87 nats of entropy (uniform: 0.91) on the recorded states, too close to chance for
    # 495 decisions to tell its weights from any other network's; at 0.02 about 0.45 (search at 0.1: 0.47 of 0.61)
    return {"env": PressurePlateModulatorEnv(robots=(2, 3, 4), env=PressurePlateConfig(max_steps=60)),
            "fresh": modulator, "shipped": modulator, "episodes": 8, "temperature": 0.02,
            "title": "Pressure plate (2–4 robots, 60-step episodes)"}


def handover():
    from wtfg.evidence import ArmSelectorClass, EndToEndClass, StructureOnly
    from wtfg.tasks.handover.config import EnvConfig
    from wtfg.tasks.handover.evidence import HandoverDecisions, SampledSelectorPolicy, record_handover_decisions
    from wtfg.tasks.handover.learned import selector

    def record(kind, seeds, known=None, temperature=None):  # every 5th step: an arm's next steps repeat its choice
        if known is None:
            return record_handover_decisions(kind, seeds, every=5, env=EnvConfig(), progress=True)
        return record_handover_decisions(
            lambda driver: SampledSelectorPolicy(known, driver, temperature=temperature), seeds, every=5,
            env=EnvConfig(), name=kind, progress=True)

    # the known generators' temperature: at 0.05 a fresh selector's choices keep 0.86 nats of entropy on the
    # expert's states and the end-to-end MLP's 0.64, against 1.86 for uniform (at 0.1: 1.47 and 1.22)
    return {"classes": [StructureOnly("selector"), ArmSelectorClass(selector), EndToEndClass("mlp")],
            "record": record, "decisions": HandoverDecisions, "episodes": 10, "temperature": 0.05,
            "kinds": ("world-task", "end-to-end", "expert", "aicon", "ld", "rl"),
            "title": "Handover (one obstacle, 500-step horizon, every 5th step)"}


TASKS = {"search": search, "pressure-plate": pressure_plate, "handover": handover}


def behaviour_for(kind, task, spec, classes, out, temperature):
    if kind == "world-task":  # a fresh modulator with fixed weights, sampled
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(GENERATOR_SEED)
            known = spec["fresh"]()
        return ModulatorBehaviour(known, greedy=False, temperature=temperature, seed=0)
    if kind == "end-to-end":  # the end-to-end class's own scorer at seeded weights, on standardised raw windows
        probe = load_or_record("world-task", task, probe_spec(spec), classes, out, temperature)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(GENERATOR_SEED)
            scorer = classes[-1].build(probe.dataset()).double()
        return NetworkBehaviour(_Standardised(scorer, probe), paths=probe.dataset().n_paths,
                                temperature=temperature, seed=0)
    if kind == "expert":
        return ExpertBehaviour()
    if kind == "aicon":
        return SteepestBehaviour()
    return ModulatorBehaviour(load_policy(spec["shipped"], task, kind), greedy=True)


def probe_spec(spec):
    """The task's spec at its own number of episodes: a known end-to-end generator standardises its raw windows
    with that recording's statistics, whatever ``--episodes`` asks of the data kinds."""
    return dict(spec, episodes=spec["default_episodes"])


def known_scorer(kind, task, spec, classes, out, temperature):
    """A task with its own recorder (the handover): the known generator's network, the world/task class's
    (``classes[1]``) or the end-to-end class's (``classes[-1]``, on raw windows standardised as the expert's
    recording gives them) at the weights of :data:`GENERATOR_SEED`."""
    probe = load_or_record("expert", task, probe_spec(spec), classes, out, temperature)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(GENERATOR_SEED)
        scorer = classes[1 if kind == "world-task" else -1].build(probe.dataset()).double()
    return scorer if kind == "world-task" else _Standardised(scorer, probe)


def load_or_record(kind, task, spec, classes, out, temperature):
    path = out / "decisions" / f"{kind}.npz"
    if path.exists():  # recorded before, perhaps with more episodes: the first ones
        decisions = spec.get("decisions", Decisions).load(path)
        if len(decisions.episodes) >= spec["episodes"]:
            return decisions.subset(decisions.arrays["episode"] < spec["episodes"])  # episodes numbered from 0
        print(f"{path} holds {len(decisions.episodes)} episodes, {spec['episodes']} asked: recording them all "
              "again (the same seeds give the same first episodes)")
    seeds = range(SEED0, SEED0 + spec["episodes"])
    if "record" in spec:
        known = known_scorer(kind, task, spec, classes, out, temperature) if kind in KNOWN else None
        decisions = spec["record"](kind, seeds, known, temperature)
    else:
        behaviour = behaviour_for(kind, task, spec, classes, out, temperature)
        decisions = record_decisions(spec["env"], behaviour, seeds, progress=True)
    decisions.save(path)
    return decisions


def task_setup(task, args):
    """``(spec, out, classes)`` of one task, its episodes from ``--episodes`` where given."""
    spec = TASKS[task]()
    spec["default_episodes"] = spec["episodes"]
    spec["episodes"] = args.episodes or spec["episodes"]
    spec["temperature"] = args.temperature or spec.get("temperature", DEFAULT_TEMPERATURE)
    return spec, OUT / task, spec.get("classes") or task_scale_classes(spec["fresh"])


def fit_config(args):
    """``NETWORK_FIT``, its curvature structure replaced by ``--structure`` where given."""
    return NETWORK_FIT if args.structure is None else dataclasses.replace(NETWORK_FIT, structure=args.structure)


def write_json(path, record):
    write_text_atomic(path, json.dumps(record, indent=1))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 150], help="sizes of the curve (and the full one)")
    p.add_argument("--replicates", type=int, default=5, help="bootstrap replicates over episodes at the full size")
    p.add_argument("--temperature", type=float, help="of the known generators' softmax (default: the task's; "
                                                     f"{DEFAULT_TEMPERATURE} on search, 0.02 on pressure plate)")
    p.add_argument("--episodes", type=int, help="episodes per kind of data (default: the task's; fewer than a "
                                               "recording holds take its first ones)")
    p.add_argument("--label", default="", help="write <kind><label>.json, a variant of a kind's study (e.g. more "
                                               "episodes) that results.md and --summary leave out")
    p.add_argument("--structure", choices=("kron", "diag"), help="the networks' curvature (default: NETWORK_FIT's "
                                                                 "kron); with --label, a variant of a kind's study")
    p.add_argument("--architectures", nargs="*", default=[], metavar="KIND",
                   help="instead: score these end-to-end encoders (e.g. mlp transformer lstm) beside world/task on "
                        "the full size of each kind's recorded decisions (<kind>-architectures.json)")
    p.add_argument("--summary", action="store_true", help="instead: write summary.md from the studies run so far")
    p.add_argument("--add-replicates", action="store_true",
                   help="instead: add --replicates bootstrap replicates to kinds already scored without them")
    args = p.parse_args()
    if args.architectures:
        return architectures(args)
    if args.summary:
        return summary()
    if args.add_replicates:
        return add_replicates(args)
    warnings.filterwarnings("ignore", category=UserWarning)
    for task in args.tasks:
        spec, out, classes = task_setup(task, args)
        for kind in args.kinds:
            if kind not in spec.get("kinds", KINDS):
                print(f"{task}: no {kind} data (kinds: {', '.join(spec['kinds'])})")
                continue
            target = out / f"{kind}{args.label}.json"
            if target.exists():
                continue
            t0 = time.time()
            decisions = load_or_record(kind, task, spec, classes, out, spec["temperature"])
            t1 = time.time()
            study = evidence_study(decisions, classes, args.sizes, data=kind, config=fit_config(args),
                                   replicates=args.replicates, progress=True)
            record = {"task": task, "kind": kind, "decisions": len(decisions), "episodes": len(decisions.episodes),
                      "record_s": t1 - t0, "evidence_s": time.time() - t1, "load": os.getloadavg()[0],
                      "torch_threads": torch.get_num_threads(), "curve": study.curve.to_dict(),
                      "temperature": spec["temperature"] if kind in KNOWN else None,
                      "structure": fit_config(args).structure,
                      "replicates": study.replicates, "markdown": study.to_markdown()}
            write_json(target, record)
            print(study.to_markdown(), flush=True)
        done = [out / f"{k}.json" for k in KINDS if (out / f"{k}.json").exists()]
        parts = [json.loads(f.read_text())["markdown"] for f in done]
        title = f"# {spec['title']}: task-scale evidence by kind of data\n\n"
        (out / "results.md").write_text(title + "\n".join(parts))


def architectures(args):
    """World/task beside several end-to-end encoders on each kind's recorded decisions (full size only)."""
    from wtfg.evidence import EndToEndClass, compare

    warnings.filterwarnings("ignore", category=UserWarning)
    for task in args.tasks:
        spec, out, base = task_setup(task, args)
        classes = base[:2] + [EndToEndClass(k) for k in args.architectures]
        for kind in args.kinds:
            target = out / f"{kind}-architectures.json"
            if not (out / "decisions" / f"{kind}.npz").exists() or target.exists():
                continue
            t0 = time.time()
            decisions = load_or_record(kind, task, spec, base, out, spec["temperature"])
            table = compare(classes, decisions.dataset(), fit_config(args))
            rows = [{"class": r.name, "d": r.d, "log_evidence": r.log_evidence, "fit": r.log_likelihood,
                     "log_occam": r.log_occam, "gamma": r.effective_parameters} for r in table.reports]
            record = {"task": task, "kind": kind, "decisions": table.reports[0].n, "rows": rows,
                      "seconds": time.time() - t0, "markdown": table.to_markdown()}
            write_json(target, record)
            print(task, kind, table.to_markdown(), flush=True)


def add_replicates(args):
    """Bootstrap replicates (whole episodes, the study's seeds) for kinds whose record has none."""
    warnings.filterwarnings("ignore", category=UserWarning)
    for task in args.tasks:
        spec, out, classes = task_setup(task, args)
        for kind in args.kinds:
            path = out / f"{kind}.json"
            if not path.exists() or json.loads(path.read_text()).get("replicates"):
                continue
            record = json.loads(path.read_text())
            decisions = load_or_record(kind, task, spec, classes, out, spec["temperature"])
            t0 = time.time()
            # the study's seeds
            reps = bootstrap_replicates(decisions, classes, args.replicates, config=fit_config(args))
            record["replicates"], record["replicates_s"] = reps, time.time() - t0
            write_json(path, record)
            print(task, kind, reps, flush=True)


def summary():
    """One table over every task and kind of data: the full-size log evidence of the three classes, the first
    class and from which N on, and world/task over end-to-end as prior volume + fit + posterior volume."""
    import numpy as np

    lines = ["| task | data | N | first (from N =) | structure-only | world/task | end-to-end | world/task − "
             "end-to-end (bootstrap range) | = fit + Occam | Occam = posterior volume − prior volume |",
             "|---|---|---:|---|---:|---:|---:|---:|---|---|"]
    for task in TASKS:
        for kind in KINDS:
            path = OUT / task / f"{kind}.json"
            if not path.exists():
                continue
            r = json.loads(path.read_text())
            curve = r["curve"]
            reports = {x["name"]: x for x in curve["tables"][-1]["reports"]}
            e2e = next(n for n in reports if n.startswith("end-to-end"))
            first = curve["winners"][-1]
            start = len(curve["winners"]) - 1
            while start > 0 and curve["winners"][start - 1] == first:
                start -= 1
            a, b = reports["world/task"], reports[e2e]
            gap = a["log_evidence"] - b["log_evidence"]
            reps = [x["world/task"] - x[e2e] for x in r.get("replicates", [])]
            spread = f" [{min(reps):.0f}, {max(reps):.0f}]" if reps else ""
            terms = (b["log_prior_volume"] - a["log_prior_volume"], a["log_likelihood"] - b["log_likelihood"],
                     a["log_posterior_volume"] - b["log_posterior_volume"])
            assert np.isclose(sum(terms), gap, atol=1e-3 * max(1.0, abs(gap)) + 1e-3 * max(map(abs, terms)))
            lines.append(f"| {task} | {kind} | {r['decisions']} | {first} ({curve['sizes'][start]}) | "
                         f"{reports['structure-only']['log_evidence']:.1f} | {a['log_evidence']:.1f} | "
                         f"{b['log_evidence']:.1f} | {gap:+.1f}{spread} | "
                         f"{terms[1]:+.1f} {terms[0] + terms[2]:+.1f} | {terms[2]:+.0f} − ({-terms[0]:+.0f}) |")
    (OUT / "summary.md").write_text("# Task-scale evidence: every task and kind of data\n\n" + "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
