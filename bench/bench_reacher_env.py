"""Reacher env steps/s including rendering of the 84x84 observation, one thread.

Run: ``python bench/bench_reacher_env.py [--steps N]``. Random actions; every step draws the
observation (there is no lazy rendering). Two rows per n_dof: the raw env, and the env as
``gymnasium.make(..., max_episode_steps=30)`` builds it (TimeLimit, order enforcing and the
passive checker around it; resets every 30 steps), which is what the training loop sees.
Target: >= 5,000 steps/s at n_dof = 50.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import dpnlab_tasks  # noqa: E402,F401
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from dpnlab_tasks.reacher import ReacherEnv  # noqa: E402

TARGET_STEPS_PER_S = 5000.0


def bench(n_dof: int, steps: int, wrapped: bool, repeats: int = 3) -> float:
    if wrapped:
        env = gym.make("dpnlab/Reacher-v0", n_dof=n_dof, max_episode_steps=30)
    else:
        env = ReacherEnv(n_dof=n_dof)
    rng = np.random.default_rng(0)
    actions = rng.integers(env.action_space.n, size=steps).tolist()
    best = 0.0
    for _ in range(repeats):
        env.reset(seed=0)
        t0 = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    print(f"reacher env steps/s (step + 84x84 render, 1 thread, best of 3 x {args.steps} steps)")
    print(f"{'n_dof':>5}  {'env':<22} {'steps/s':>10}  {'us/step':>8}  target")
    for n in (5, 50):
        for wrapped in (False, True):
            sps = bench(n, args.steps, wrapped)
            label = "gymnasium.make(T=30)" if wrapped else "ReacherEnv"
            mark = ""
            if n == 50:
                ok = sps >= TARGET_STEPS_PER_S
                mark = f">= {TARGET_STEPS_PER_S:,.0f}: {'ok' if ok else 'MISSED'}"
            print(f"{n:>5}  {label:<22} {sps:>10,.0f}  {1e6 / sps:>8.1f}  {mark}")


if __name__ == "__main__":
    main()
