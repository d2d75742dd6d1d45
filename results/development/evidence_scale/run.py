"""Evidence at the policies' own scale on the search task (issue: evidence at the policies' scale).

Records decisions through the search task's own graph (``SearchModulatorEnv``, 2–5 targets, 60
steps per episode, seeds from 2,000,000 on: disjoint from every training seed) for five kinds of
data — a known world/task policy and a known end-to-end policy (the sanity check), the TSP expert,
AICON, the shipped RL modulator — and scores structure-only, world/task (the B.1 modulator without
the steepest-path prior) and end-to-end (the shipped MLP encoder on the raw window) on each, at
growing numbers of decisions. Writes ``decisions/<kind>.npz``, ``<kind>.json`` and ``results.md``.

    python results/development/evidence_scale/run.py [--episodes 12] [--sizes 50 150 600]

Resumable: a kind whose ``<kind>.json`` exists is skipped.
"""

import argparse
import json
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
from wtfg.evidence.scale import NETWORK_FIT, _Standardised, evidence_study, task_scale_classes
from wtfg.tasks.search.env import SearchConfig
from wtfg.tasks.search.modulated import SearchModulatorEnv, modulator

from wtfg.models import load_policy

OUT = Path(__file__).parent
SEED0 = 2_000_000
GENERATOR_SEED = 5


def fresh():
    return modulator(steepest_prior=None)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 150, 600])
    p.add_argument("--kinds", nargs="+", default=["world-task", "end-to-end", "expert", "aicon", "rl"])
    p.add_argument("--temperature", type=float, default=0.1)
    args = p.parse_args()
    warnings.filterwarnings("ignore", category=UserWarning)
    env = SearchModulatorEnv(targets=(2, 3, 4, 5), env=SearchConfig(max_steps=args.steps))
    seeds = range(SEED0, SEED0 + args.episodes)
    classes = task_scale_classes(fresh)
    torch.manual_seed(GENERATOR_SEED)  # not the classes' prior seed (0): the prior is not centred on the generator
    known = fresh()
    behaviours = {
        "world-task": lambda: ModulatorBehaviour(known, greedy=False, temperature=args.temperature, seed=0),
        "expert": ExpertBehaviour, "aicon": SteepestBehaviour,
        "rl": lambda: ModulatorBehaviour(load_policy(modulator, "search", "rl"), greedy=True),
    }
    for kind in args.kinds:
        if (OUT / f"{kind}.json").exists():
            continue
        t0 = time.time()
        path = OUT / "decisions" / f"{kind}.npz"
        if path.exists():
            decisions = Decisions.load(path)
        else:
            if kind == "end-to-end":  # the end-to-end class's own scorer at seeded weights, on standardised raw
                probe = Decisions.load(OUT / "decisions" / "world-task.npz")
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(GENERATOR_SEED)
                    scorer = classes[-1].build(probe.dataset()).double()
                behaviour = NetworkBehaviour(_Standardised(scorer, probe), paths=probe.dataset().n_paths,
                                             temperature=args.temperature, seed=0)
            else:
                behaviour = behaviours[kind]()
            decisions = record_decisions(env, behaviour, seeds, progress=True)
            decisions.save(path)
        t1 = time.time()
        study = evidence_study(decisions, classes, args.sizes, data=kind, config=NETWORK_FIT, progress=True)
        record = {"kind": kind, "decisions": len(decisions), "episodes": len(decisions.episodes),
                  "record_s": t1 - t0, "evidence_s": time.time() - t1, "curve": study.curve.to_dict(),
                  "markdown": study.to_markdown()}
        (OUT / f"{kind}.json").write_text(json.dumps(record, indent=1))
        print(study.to_markdown(), flush=True)
    done = [OUT / f"{k}.json" for k in args.kinds if (OUT / f"{k}.json").exists()]
    parts = [json.loads(f.read_text())["markdown"] for f in done]
    (OUT / "results.md").write_text("# Search: task-scale evidence by kind of data\n\n" + "\n".join(parts))


if __name__ == "__main__":
    main()
