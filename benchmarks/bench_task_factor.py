"""Cost of the task factor: modulator decisions and PPO updates against team size and path count.

    python benchmarks/bench_task_factor.py                 # N ∈ {1, 2, 4, 8}, P ∈ {2, 5, 10}
    python benchmarks/bench_task_factor.py --robots 2 6 --paths 4 --repeat 5

Prints, per (robots N, paths P): the time of one greedy decision for one team (what a control
step adds), of a batched decision for 400 teams (a PPO minibatch's forward pass), and of one
PPO minibatch update (forward, backward, two Adam steps), each the best of --repeat runs, on
one torch thread.
"""

from __future__ import annotations

import argparse
import time

import torch

from wtfg.modulator import ModulatorInput, PathModulator
from wtfg.ppo import PPO, CentralCritic, PPOConfig


def batch(B, N, P, g):
    return ModulatorInput(torch.randn(B, N, 8, generator=g), torch.randn(B, 11, generator=g),
                          torch.randn(B, N, P, 2, generator=g), torch.ones(B, N, dtype=torch.bool),
                          torch.ones(B, N, P, dtype=torch.bool))


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--paths", type=int, nargs="+", default=[2, 5, 10])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    print(f"task factor timings (best of {args.repeat}, 1 torch thread; shared 2-core machine: ±30 %)")
    print(f"{'N':>3} {'P':>3} {'decide 1 team [ms]':>19} {'decide 400 [ms]':>16} {'PPO minibatch [ms]':>19}")
    for N in args.robots:
        for P in args.paths:
            t1, t400, tu = time_case(N, P, g, args.repeat)
            print(f"{N:>3} {P:>3} {1e3 * t1:>19.2f} {1e3 * t400:>16.1f} {1e3 * tu:>19.1f}")


def time_case(N: int, P: int, g: torch.Generator, repeat: int) -> tuple[float, float, float]:
    """Seconds of one greedy decision for one team and for 400, and of one PPO minibatch update of 400."""
    torch.manual_seed(0)
    policy, critic = PathModulator(8, 11, 2), CentralCritic(8, 11, 2)
    ppo = PPO(policy, critic, PPOConfig())
    one, many = batch(1, N, P, g), batch(400, N, P, g)
    with torch.no_grad():
        t1 = best(lambda: policy(one, greedy=True), repeat * 10)
        t400 = best(lambda: policy(many, greedy=True), repeat)
        action = policy(many, generator=g).action

    def update():
        d = policy(many, action=action)
        loss = -(d.log_prob.mean()) + ((critic(many) - 1.0) ** 2).mean()
        ppo.policy_opt.zero_grad()
        ppo.critic_opt.zero_grad()
        loss.backward()
        ppo.policy_opt.step()
        ppo.critic_opt.step()

    return t1, t400, best(update, repeat)

if __name__ == "__main__":
    main()
