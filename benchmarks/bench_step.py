"""Per-control-step cost of an AICON graph: estimation, gradient paths and action selection.

Run ``python benchmarks/bench_step.py`` (about 2 minutes on a 2-core machine) or see ``--help``.

What is benchmarked
-------------------
*demo*: the size and settings of ``wtfg demo`` (:mod:`wtfg.tasks.demo.point_robot`: 20 Hz, its priors and noises,
steepest rule with gain 60, goal ``½‖x_t − x_r‖²``) — a 2-D point robot ``x`` driven by a
velocity action through :class:`wtfg.factors.Velocity`, with a noisy position sensor on every
step; a static 2-D target ``t`` estimated one-directionally from a relative measurement
``h = t - x - z`` on every 4th step. 2 estimators, 2 interconnections, 2 paths. (``wtfg demo``
itself sees the target through ``RangeBearing2D``; this benchmark keeps to ``DirectMeasurement``,
``Velocity`` and an analytic-Jacobian ``FunctionInterconnection``.)

*N estimators* (``--sizes``, default 5 10 20 40): a tree of 2-D estimators.

- ``R = max(1, N // 5)`` robots ``r{i}``: :class:`~wtfg.factors.Velocity` process driven by
  the action ``v{i}`` (bounded to ``[-1, 1]``), and a noisy position sensor
  (:class:`~wtfg.factors.DirectMeasurement`) that misses ~20 % of the steps at random.
- ``T = N - R`` static targets. The first ``ceil(T / 2)`` are observed from a robot (round
  robin) through a relative measurement ``h = t - r - z``; the others from one of those
  targets (``h = t2 - t1 - z``), so the tree is up to three estimators deep. Each is a
  :class:`wtfg.FunctionInterconnection` with analytic Jacobians and ``updates=(target,)``
  (one-directional: the robots are never updated from the targets). Target ``j``'s sensor
  reports on every 3rd step, staggered by ``j`` (asynchronous).
- One goal per target: the (smoothed) distance between the target's root robot and the
  target. Each goal has two paths (goal → robot → action, goal → target → … → robot →
  action), so there are ``N`` interconnections and ``2T`` paths: linear in ``N``.

The simulated world is closed-loop: the true robots move by the chosen actions, the targets
stay put, measurements are truth plus Gaussian noise (fixed seed).

How a step is timed
-------------------
Each control step is split into three timed parts (``time.perf_counter``), all library calls
being public except one read of ``AiconGraph._last``:

1. **estimation**: ``graph.step(z, u, gradients=False)`` — every GTSAM smoother update
   (process + custom factors, iSAM2 update, estimate, marginal covariance), plus the no-grad
   goal-cost evaluation ``step`` does when gradients are off (a few µs per goal).
2. **paths**: ``wtfg.paths.compute_paths(graph, records, u[, available])`` with
   ``records, _, u = graph._last`` (and the step's ``goal_available``) — exactly the call
   ``step(gradients=True)`` makes after the estimators have updated: the torch twin of every
   on-path update, the goal costs on the twin and the chained VJPs (:func:`gradient_paths`).
3. **action**: the steepest-path rule :class:`wtfg.rules.Steepest` (absolute form) — for each
   action, ``PathGradients.for_action``, pick the available path gradient of largest norm,
   ``a = -w · g``, ``Action.clip``.

So ``estimation + paths`` is ``step(gradients=True)`` (where ``step`` evaluates the goals
on the beliefs only when gradients are off, that evaluation is counted once too many).
``--check`` verifies that: it steps a second, identical graph with ``step(gradients=True)`` in
lockstep (so both see the same machine load) and compares the medians; they agreed within 2 %.

The table gives the median over ``--steps`` steps (after ``--warmup`` untimed ones) of each
part and of their per-step sum (``total``; so the parts need not add up exactly to it), from
the best of ``--repeat`` runs (lowest median total; the sizes run in turn, so that a burst of
load on a shared machine spoils one run of each rather than every run of one),
``steps/s = 1 / total``, and ``µs/est = total / estimators``: roughly constant when the cost is
linear in the graph size.

``torch.set_num_threads(1)``: the tensors are tiny (2×2), so intra-op threading only adds
overhead; with 2 threads on a loaded 2-core machine small-tensor ops get much slower.
"""

from __future__ import annotations

import argparse
import csv
import importlib.metadata
import math
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from wtfg.factors import DirectMeasurement, Velocity

import wtfg
from wtfg.paths import compute_paths
from wtfg.rules import Steepest

DT = 0.1
W = 10.0  # action gain of the steepest-path rule (the path gradients are ~dt-sized)
DEMO_TARGET = 1000  # steps/s wanted on the demo graph


# --------------------------------------------------------------------------------------------
# Graph construction
# --------------------------------------------------------------------------------------------


def _rel_residual(t, r, z):
    return t - r - z


def _rel_jacobians(t, r, z):
    B, n = t.shape
    eye = torch.eye(n, dtype=t.dtype).expand(B, n, n)
    return eye, -eye, -eye


def _distance(a, b):
    d = a.mean - b.mean
    return torch.sqrt(d @ d + 1e-6)


def relative(name: str, target: str, base: str, sensor: str) -> wtfg.FunctionInterconnection:
    """``h = target - base - z``, updating only ``target``."""
    return wtfg.FunctionInterconnection(
        name, (target, base, sensor), 2, _rel_residual, jacobians=_rel_jacobians, updates=(target,)
    )


@dataclass
class Scenario:
    """A graph plus the synthetic world that feeds it."""

    label: str
    graph: wtfg.AiconGraph
    robots: list[str]  # robot estimator names
    robot_sensor: dict[str, str]  # robot -> its position sensor
    robot_action: dict[str, str]  # robot -> its velocity action
    rel: list[tuple[str, str, str, int]]  # (sensor, target, base, period)
    true: dict[str, np.ndarray]  # true 2-D position of every estimated quantity
    pos_noise: float
    rel_noise: float
    pos_dropout: float
    dt: float = DT
    rule: Steepest = field(default_factory=lambda: Steepest(W, incremental=False))


def _half_squared_distance(a, b):
    d = b.mean - a.mean
    return 0.5 * (d * d).sum()


def demo_scenario(rng: np.random.Generator) -> Scenario:
    """The ``wtfg demo`` size and settings (20 Hz, gain 60, the same priors, noises and goal),
    with the linear relative measurement in place of the demo's range-bearing sensor."""
    pos_noise, rel_noise, dt = 0.05, 0.05, 0.05
    g = wtfg.Graph()
    g.add(
        wtfg.Action("v", 2, low=-1.0, high=1.0),
        wtfg.Sensor("p", 2, pos_noise**2),
        wtfg.Sensor("zt", 2, rel_noise**2),
        wtfg.RecursiveEstimator("x", 2, ([0.0, 0.0], [0.1**2] * 2), Velocity("v", dt), process_noise=0.02**2),
        wtfg.RecursiveEstimator("t", 2, ([0.5, 0.0], [2.0**2] * 2), process_noise=1e-8),
        DirectMeasurement("x_p", "x", "p", 2),
        relative("t_rel", "t", "x", "zt"),
        wtfg.Goal("reach", ("x", "t"), _half_squared_distance),
    )
    angle = rng.uniform(-math.pi, math.pi)
    true = {"x": np.zeros(2), "t": rng.uniform(1.0, 1.8) * np.array([math.cos(angle), math.sin(angle)])}
    return Scenario("demo", g.build(), ["x"], {"x": "p"}, {"x": "v"}, [("zt", "t", "x", 4)], true,
                    pos_noise, rel_noise, 0.0, dt, Steepest(60.0, incremental=False))


def tree_scenario(n: int, rng: np.random.Generator) -> Scenario:
    """``n`` estimators: robots plus a two-level tree of targets (see the module docstring)."""
    if n < 2:
        raise ValueError("a size needs at least 2 estimators (a robot and a target)")
    pos_noise, rel_noise = 0.05, 0.1
    n_rob = max(1, n // 5)
    n_tgt = n - n_rob
    n_first = math.ceil(n_tgt / 2)
    g = wtfg.Graph()
    robots, rs, ra, rel, true = [], {}, {}, [], {}
    for i in range(n_rob):
        r, v, p = f"r{i}", f"v{i}", f"p{i}"
        start = rng.uniform(-1, 1, 2)
        g.add(
            wtfg.Action(v, 2, low=-1.0, high=1.0),
            wtfg.Sensor(p, 2, pos_noise**2),
            wtfg.RecursiveEstimator(r, 2, (start, [0.01, 0.01]), Velocity(v, DT), process_noise=1e-4),
            DirectMeasurement(f"{r}_{p}", r, p, 2),
        )
        robots.append(r)
        rs[r], ra[r], true[r] = p, v, start
    root = {}
    for j in range(n_tgt):
        t, z = f"t{j}", f"z{j}"
        base = robots[j % n_rob] if j < n_first else f"t{(j - n_first) % n_first}"
        root[t] = base if base in rs else root[base]
        true[t] = rng.uniform(-5, 5, 2)
        g.add(
            wtfg.Sensor(z, 2, rel_noise**2),
            wtfg.RecursiveEstimator(t, 2, ([0.0, 0.0], [4.0, 4.0]), process_noise=1e-6),
            relative(f"{t}_rel", t, base, z),
            wtfg.Goal(f"reach_{t}", (root[t], t), _distance),
        )
        rel.append((z, t, base, 3))
    return Scenario(f"{n}", g.build(), robots, rs, ra, rel, true, pos_noise, rel_noise, 0.2)


# --------------------------------------------------------------------------------------------
# Simulation and the policy
# --------------------------------------------------------------------------------------------


def measure(sc: Scenario, k: int, rng: np.random.Generator) -> dict[str, np.ndarray | None]:
    z: dict[str, np.ndarray | None] = {}
    for r, p in sc.robot_sensor.items():
        missing = sc.pos_dropout > 0 and rng.random() < sc.pos_dropout
        z[p] = None if missing else sc.true[r] + rng.normal(0, sc.pos_noise, 2)
    for j, (s, t, base, period) in enumerate(sc.rel):
        if (k + j) % period == 0:
            z[s] = sc.true[t] - sc.true[base] + rng.normal(0, sc.rel_noise, 2)
        else:
            z[s] = None
    return z


@dataclass(frozen=True)
class _Paths:
    paths: wtfg.PathGradients


def steepest_path_actions(sc: Scenario, pg: wtfg.PathGradients) -> dict[str, torch.Tensor]:
    """For each action: the available path gradient of largest norm, ``a = -w g``, clipped.

    This is :class:`wtfg.rules.Steepest` (``incremental=False``), the rule ``wtfg demo`` runs.
    """
    return sc.rule(sc.graph, _Paths(pg), {})


def gradient_paths(graph: wtfg.AiconGraph, res: wtfg.StepResult) -> wtfg.PathGradients:
    """The path computation ``step(gradients=True)`` would have run after this step."""
    records, _, u = graph._last
    return compute_paths(graph, records, u, res.goal_available)


class Loop:
    """One closed-loop run of a scenario, advanced a control step at a time by :meth:`tick`."""

    def __init__(self, sc: Scenario, seed: int, *, fused: bool = False):
        self.sc, self.fused = sc, fused
        self.rng = np.random.default_rng(seed)
        self.u: dict[str, torch.Tensor] = {}
        self.k = 0
        sc.graph.reset()

    def tick(self) -> tuple[float, float, float]:
        """One step; returns seconds spent in estimation, paths and action.

        ``fused``: time ``step(gradients=True)`` as one call instead (reported as estimation).
        """
        sc, graph, u = self.sc, self.sc.graph, self.u
        # the world moves by the actions chosen last step, then is measured
        for r in sc.robots:
            a = sc.robot_action[r]
            if a in u:
                sc.true[r] = sc.true[r] + sc.dt * u[a].numpy()
        z = measure(sc, self.k, self.rng)
        clock = time.perf_counter
        t0 = clock()
        if self.fused:
            pg = graph.step(z, u, gradients=True).paths
            t1 = t2 = clock()
        else:
            res = graph.step(z, u, gradients=False)
            t1 = clock()
            pg = gradient_paths(graph, res)
            t2 = clock()
        self.u = steepest_path_actions(sc, pg)
        t3 = clock()
        self.k += 1
        return t1 - t0, t2 - t1, t3 - t2


def run(sc: Scenario, steps: int, warmup: int, seed: int) -> dict[str, list[float]]:
    """Closed-loop run; returns per-step seconds of each part (timed steps only)."""
    loop = Loop(sc, seed)
    times = {"estimation": [], "paths": [], "action": [], "total": []}
    for k in range(warmup + steps):
        e, p, a = loop.tick()
        if k >= warmup:
            times["estimation"].append(e)
            times["paths"].append(p)
            times["action"].append(a)
            times["total"].append(e + p + a)
    return times


def check(make, steps: int, warmup: int, seed: int) -> tuple[float, float]:
    """Median ``step(gradients=True)`` and median ``estimation + paths``, in seconds, from two
    identical scenarios stepped in lockstep (alternating which goes first), so both see the
    same machine load."""
    split = Loop(make(np.random.default_rng(seed)), seed)
    fused = Loop(make(np.random.default_rng(seed)), seed, fused=True)
    ts, tf = [], []
    for k in range(warmup + steps):
        order = (split, fused) if k % 2 else (fused, split)
        got = {id(loop): loop.tick() for loop in order}
        if k >= warmup:
            ts.append(sum(got[id(split)][:2]))
            tf.append(got[id(fused)][0])
    return statistics.median(tf), statistics.median(ts)


# --------------------------------------------------------------------------------------------
# Reporting
# --------------------------------------------------------------------------------------------


def machine() -> str:
    def ver(pkg):
        try:
            return importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            return "?"

    load = ""
    if hasattr(os, "getloadavg"):
        load = " | load avg {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (
        f"{platform.platform()} | {cpu} | {os.cpu_count()} CPUs{load}\n"
        f"python {platform.python_version()} | torch {torch.__version__} (threads {torch.get_num_threads()}) | "
        f"gtsam {ver('gtsam')} | numpy {np.__version__} | wtfg {wtfg.__version__}"
    )


COLUMNS = [
    ("graph", "{}"), ("estimators", "{}"), ("interconn", "{}"), ("paths", "{}"),
    ("estim_ms", "{:.3f}"), ("paths_ms", "{:.3f}"), ("action_ms", "{:.3f}"), ("total_ms", "{:.3f}"),
    ("steps/s", "{:.0f}"), ("us/est", "{:.0f}"),
]


def row(sc: Scenario, times: dict[str, list[float]]) -> dict[str, object]:
    s = sc.graph.structure
    med = {k: statistics.median(v) for k, v in times.items()}
    n = len(s.estimators)
    return {
        "graph": sc.label, "estimators": n, "interconn": len(s.interconnections), "paths": len(sc.graph.paths),
        "estim_ms": 1e3 * med["estimation"], "paths_ms": 1e3 * med["paths"], "action_ms": 1e3 * med["action"],
        "total_ms": 1e3 * med["total"], "steps/s": 1.0 / med["total"], "us/est": 1e6 * med["total"] / n,
    }


def print_table(rows: list[dict[str, object]]) -> None:
    cells = [[fmt.format(r[c]) for c, fmt in COLUMNS] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) for i, (c, _) in enumerate(COLUMNS)]
    print("  ".join(c.rjust(w) for (c, _), w in zip(COLUMNS, widths)))
    print("  ".join("-" * w for w in widths))
    for x in cells:
        print("  ".join(v.rjust(w) for v, w in zip(x, widths)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Benchmark one AICON control step (estimation, gradient paths, action) vs graph size.",
        epilog="Times are medians per control step; see the module docstring for what each part covers.",
    )
    p.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 20, 40],
                   help="numbers of estimators of the tree graphs (default: 5 10 20 40)")
    p.add_argument("--steps", type=int, default=500, help="timed control steps per graph (default: 500)")
    p.add_argument("--warmup", type=int, default=50, help="untimed steps first (default: 50)")
    p.add_argument("--repeat", type=int, default=3,
                   help="runs per graph; each row is the run with the lowest median total (default: 3)")
    p.add_argument("--no-demo", action="store_true", help="skip the 2-estimator demo graph row")
    p.add_argument("--csv", metavar="PATH", help="also write the table as CSV")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: 1)")
    p.add_argument("--check", action="store_true",
                   help="also time step(gradients=True) as one call and compare with estimation + paths")
    args = p.parse_args(argv)
    if args.steps < 1 or args.warmup < 0 or args.repeat < 1:
        p.error("--steps and --repeat must be >= 1 and --warmup >= 0")

    torch.set_num_threads(args.threads)
    print(machine())
    print(f"{args.steps} steps after {args.warmup} warm-up, median per control step, best of {args.repeat} runs\n"
          "estim = step(gradients=False), paths = compute_paths, action = steepest-path rule\n")

    scenarios = []
    if not args.no_demo:
        scenarios.append(lambda rng: demo_scenario(rng))
    scenarios += [lambda rng, n=n: tree_scenario(n, rng) for n in args.sizes]

    rows: list[dict | None] = [None] * len(scenarios)
    for rep in range(args.repeat):  # the sizes in turn, so a burst of load hits one repeat of each
        for i, make in enumerate(scenarios):
            sc = make(np.random.default_rng(args.seed))
            r = row(sc, run(sc, args.steps, args.warmup, args.seed))
            if rows[i] is None or r["total_ms"] < rows[i]["total_ms"]:
                rows[i] = r
            print(f"  repeat {rep + 1}/{args.repeat} {sc.label}: {r['total_ms']:.3f} ms/step",
                  file=sys.stderr, flush=True)
    checks = []
    for make in scenarios if args.check else ():
        sc = make(np.random.default_rng(args.seed))
        fused, split = check(make, args.steps, args.warmup, args.seed)
        checks.append((sc.label, 1e3 * fused, 1e3 * split))

    print_table(rows)
    demo = next((r for r in rows if r["graph"] == "demo"), None)
    if demo is not None:
        verdict = "met" if demo["steps/s"] >= DEMO_TARGET else "NOT met"
        print(f"\ndemo graph: {demo['steps/s']:.0f} steps/s (target >= {DEMO_TARGET}: {verdict})")
    if checks:
        print("\ncheck: median step(gradients=True) vs median(estimation + paths), ms")
        for label, fused, split in checks:
            print(f"  {label:>6}: {fused:.3f} vs {split:.3f} ({100 * (split - fused) / fused:+.1f} %)")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=[c for c, _ in COLUMNS])
            w.writeheader()
            w.writerows({k: round(v, 6) if isinstance(v, float) else v for k, v in r.items()} for r in rows)
        print(f"\nwrote {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
