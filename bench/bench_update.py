"""UpdatePNetwork cost, side by side: signals once per target update vs per minibatch; fused vs unfused Adam.

θ⁻ is fixed within a sub-problem of Algorithm 1, so the teaching signals for all of D can be
computed once per target update instead of per minibatch (two target forward passes per
minibatch for DPN). Both forms run here in one process on the same data and seed, and the
ratio is printed. Also: ms per gradient step (Nature CNN, batch 32) and seconds per DPN
iteration at Table 1's values (M=5, T=30, E=450, N=2, U=80), the latter measured on one
episode's update at a full memory and multiplied out.

Adam: the agents' ``make_adam`` (fused kernel) against torch's default multi-tensor Adam, same
net and data, ``--rounds`` rounds alternating which goes first; ms per gradient step (the
median round) and the ratio. At batch 32 a step is bound by passes over the parameters.

Run: ``python bench/bench_update.py [--threads 2] [--epochs 5] [--rounds 4]``
"""

from __future__ import annotations

import argparse
import statistics
import time

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
import torch
from common import bench_cfg, describe, filled_memory, start

from dpnlab.agents import agent_class
from dpnlab.memory import Memory


def timed_update(algo: str, memory: Memory, epochs: int, precompute: bool) -> tuple[float, int]:
    cfg = bench_cfg(algo, epochs=epochs, target_updates=2)
    agent = agent_class(cfg.algo.family)(cfg, (84, 84, 1), 25, torch.device("cpu"), 2400)
    t0 = time.perf_counter()
    agent.update(memory, cfg.learn.target_updates, precompute=precompute)
    return time.perf_counter() - t0, agent.grad_steps


def adam_rounds(algo: str, memory: Memory, epochs: int, rounds: int) -> dict[str, float]:
    """ms per gradient step of one UpdatePNetwork (N=1), fused Adam (ours) vs torch's default."""
    cfg = bench_cfg(algo, epochs=epochs, target_updates=1)
    agents = {}
    for kind in ("fused", "default"):
        agents[kind] = agent_class(cfg.algo.family)(cfg, (84, 84, 1), 25, torch.device("cpu"), 2400)
        if kind == "default":
            agents[kind].optim = torch.optim.Adam(agents[kind].net.parameters(), lr=cfg.learn.lr)
        agents[kind].update(memory, 1)   # warm-up
    ms: dict[str, list[float]] = {k: [] for k in agents}
    for r in range(rounds):
        for kind in (("fused", "default") if r % 2 == 0 else ("default", "fused")):
            a = agents[kind]
            g0, t0 = a.grad_steps, time.perf_counter()
            a.update(memory, 1)
            ms[kind].append(1000 * (time.perf_counter() - t0) / (a.grad_steps - g0))
    return {k: statistics.median(v) for k, v in ms.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=5, help="U for the timed updates (Table 1 uses 80)")
    ap.add_argument("--rounds", type=int, default=4, help="alternating rounds of the Adam comparison")
    args = ap.parse_args()
    machine = start(args.threads)
    memory = filled_memory(450, seed=0)
    print(f"{describe(machine)}; |D|=450, batch 32, N=2, U={args.epochs}")
    rows = []
    for algo in ("dpn", "ddpn"):
        timed_update(algo, memory, 1, True)  # warm-up
        t_pre, steps = timed_update(algo, memory, args.epochs, precompute=True)
        t_mb, _ = timed_update(algo, memory, args.epochs, precompute=False)
        rows.append((algo, t_pre, t_mb, steps))
    print(f"{'algo':6} {'once per θ⁻ (s)':>16} {'per minibatch (s)':>18} {'speedup':>8} {'ms/grad step':>13}")
    for algo, t_pre, t_mb, steps in rows:
        print(f"{algo:6} {t_pre:16.2f} {t_mb:18.2f} {t_mb / t_pre:7.2f}x {1000 * t_pre / steps:13.1f}")
    # Seconds per DPN iteration at Table 1: M episodes, each one UpdatePNetwork(N=2, U=80) over
    # D (growing to E=450); estimate with the full-memory cost, an upper bound.
    algo, t_pre, _, steps = rows[1]
    per_epoch = t_pre / (2 * args.epochs)
    print(f"ddpn iteration at Table 1 (M=5, N=2, U=80, |D|=450): ≈ {5 * 2 * 80 * per_epoch:.0f} s "
          f"(upper bound: full D every episode; env time is negligible for the reacher)")
    print(f"{'algo':6} {'fused Adam (ms/step)':>21} {'default Adam':>13} {'fused speed-up':>15}")
    for algo in ("dpn", "ddpn"):
        ms = adam_rounds(algo, memory, args.epochs, args.rounds)
        print(f"{algo:6} {ms['fused']:21.1f} {ms['default']:13.1f} {ms['default'] / ms['fused']:14.2f}x", flush=True)


if __name__ == "__main__":
    main()
