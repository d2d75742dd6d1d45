"""The training loop around :class:`wtfg.ppo.PPO`: curves, checkpoints, resume after an interruption.

``out/`` receives ``curve.csv`` (one row per PPO iteration: frames, episodes, mean episode
return, losses, wall time, and any ``metrics`` dict the batch carries), ``curve.png`` and
``checkpoint.pt`` (policy, critic, optimisers, random state, iteration), rewritten atomically
every ``checkpoint_every`` iterations. Running again with the same ``out`` resumes from the
checkpoint, and the curve is cut back to it, so an interrupted and resumed run gives the same
numbers as an uninterrupted one.
"""

from __future__ import annotations

import csv
import itertools
import time
from pathlib import Path

import torch

from wtfg.checkpoint import load_checkpoint, save_checkpoint
from wtfg.ppo import PPO, ModulatorEnv

FIELDS = ("iteration", "frames", "episodes", "mean_return", "policy_loss", "critic_loss", "entropy", "wall_s")


def train(ppo: PPO, env: ModulatorEnv, iterations: int, out: str | Path, *, seed: int = 0,
          checkpoint_every: int = 1, resume: bool = True, progress: bool = False, stop=None) -> list[dict]:
    """Run ``iterations`` PPO iterations (collect ``frames_per_batch`` team steps, update); returns the curve.

    ``stop(iteration)`` may return True to end early (after that iteration's checkpoint).
    """
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt, curve_path = out / "checkpoint.pt", out / "curve.csv"
    generator = torch.Generator().manual_seed(seed)
    start, episodes, frames, curve = 0, 0, 0, []
    if resume and ckpt.exists():
        state = load_checkpoint(ckpt)
        ppo.load_state_dict(state["ppo"])
        generator.set_state(state["generator"])
        start, episodes, frames = state["iteration"], state["episodes"], state["frames"]
        check_budget(start, iterations, out)
        curve = [r for r in read_curve(curve_path) if int(r["iteration"]) <= start]
    t0 = time.perf_counter() - (float(curve[-1]["wall_s"]) if curve else 0.0)
    for it in tqdm(range(start, iterations), desc="PPO", disable=not progress, initial=start, total=iterations):
        seeds = itertools.count(seed * 1_000_003 + episodes)
        rollout = ppo.collect(env, ppo.config.frames_per_batch, seeds, generator)
        stats = ppo.update(rollout, generator)
        episodes += len(rollout.episode_returns)
        frames += len(rollout.actions)
        returns = torch.tensor(rollout.episode_returns)
        row = {"iteration": it + 1, "frames": frames, "episodes": episodes, "mean_return": float(returns.mean()),
               **stats, "wall_s": time.perf_counter() - t0}
        row.update(getattr(rollout, "metrics", {}))  # a task's own per-batch figures (the handover's success rate)
        curve.append(row)
        if (it + 1) % checkpoint_every == 0 or it + 1 == iterations:
            _write_curve(curve_path, curve)
            save_checkpoint(ckpt, {"ppo": ppo.state_dict(), "generator": generator.get_state(),
                                   "iteration": it + 1, "episodes": episodes, "frames": frames})
        if stop is not None and stop(it + 1):
            break
    _plot_curve(out / "curve.png", curve)
    return curve


def check_budget(done: int, iterations: int, out: Path) -> None:
    """Refuse to resume a run of ``done`` iterations with a smaller budget (it would be reported as the budget)."""
    if done > iterations:
        raise ValueError(f"the run in {out} already has {done} iterations, more than the {iterations} asked for: "
                         f"ask for at least {done} (more extends it), or --overwrite to start over")


def read_curve(path: Path) -> list[dict]:
    """The rows of a ``curve.csv`` (strings, as written); empty when there is none."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _write_curve(path: Path, curve: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS + tuple(k for k in curve[0] if k not in FIELDS) if curve else FIELDS)
        w.writeheader()
        w.writerows(curve)
    tmp.replace(path)


def _plot_curve(path: Path, curve: list[dict]) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 3.2))
    ax = fig.add_subplot()
    ax.plot([float(r["frames"]) for r in curve], [float(r["mean_return"]) for r in curve], "o-")
    ax.set(xlabel="environment steps (team)", ylabel="mean episode return", title="training curve")
    rates = [k for k in curve[-1] if k.endswith("_rate")] if curve else []
    if rates:  # a task's rates (the handover's success and grasp rates) on a second axis
        ax2 = ax.twinx()
        for i, k in enumerate(rates):
            ax2.plot([float(r["frames"]) for r in curve], [float(r[k]) for r in curve], "s--", color=f"C{i + 1}",
                     label=k.replace("_", " "))
        ax2.set(ylabel="rate (sampled episodes)", ylim=(-0.05, 1.05))
        ax2.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
