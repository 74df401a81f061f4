"""What Eq. 18 on the fixed evaluation set costs an UpdatePNetwork, side by side in one run.

Every value-based learner measures Eq. 18 on the task's fixed set of transitions
(:mod:`dpnlab.eval_set`, ``learn.eval_set``: E = 450 for the reacher) after each target update
(:func:`dpnlab.diagnostics.fixed_set_error`: two forward passes over the set, no gradient).
That cost is fixed per target update while the fitting grows with U, so its share is largest at
the CPU budgets' small U. Measured here: one UpdatePNetwork (N=2, |D|=450, batch 32) of DDPN
and of the ``_episode`` DQN at each ``--epochs`` value, with the set and without it, alternated
over ``--rounds`` rounds on the same agents (so a change of load hits both), and printed as
seconds and the ratio with/without.

Run: ``python bench/bench_eval_set.py [--epochs 3,10] [--rounds 3] [--threads 2]``
→ runs/bench/eval_set.json
"""

from __future__ import annotations

import argparse
import time

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
import numpy as np
import torch
from common import N_ACTIONS, OBS, bench_cfg, describe, filled_memory, start, write

from dpnlab.agents import agent_class

SET = 450   # learn.eval_set's default for the reacher: E


def timed(agent, memory, n: int) -> float:
    t0 = time.perf_counter()
    agent.update(memory, n)
    return time.perf_counter() - t0


def measure(algo: str, epochs: int, rounds: int, memory, eval_set) -> dict[str, float]:
    """Median seconds of one UpdatePNetwork without and with the fixed set, alternated."""
    cfg = bench_cfg(algo, epochs=epochs, target_updates=2)
    agents = {k: agent_class(cfg.algo.family)(cfg, OBS, N_ACTIONS, torch.device("cpu"), 2400)
              for k in ("without", "with")}
    agents["with"].eval_set = eval_set
    for a in agents.values():
        timed(a, memory, 1)   # warm-up
    secs: dict[str, list[float]] = {k: [] for k in agents}
    for r in range(rounds):
        for kind in (("without", "with") if r % 2 == 0 else ("with", "without")):
            secs[kind].append(timed(agents[kind], memory, cfg.learn.target_updates))
    out = {k: float(np.median(v)) for k, v in secs.items()}
    return out | {"ratio": out["with"] / out["without"],
                  "per_target_update_ms": 1000 * (out["with"] - out["without"]) / cfg.learn.target_updates}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--epochs", default="3,10", help="U values (the CPU presets use 3, Table 1 80)")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    machine = start(args.threads)
    memory = filled_memory(450, seed=0, obs=OBS, n_actions=N_ACTIONS)
    eval_set = filled_memory(SET, seed=1, obs=OBS, n_actions=N_ACTIONS).all()
    print(f"{describe(machine)}; |D|=450, batch 32, N=2, fixed set {SET} transitions")
    print(f"{'algo':12} {'U':>3} {'without (s)':>12} {'with (s)':>9} {'with/without':>13} {'ms per target update':>21}")
    rows = []
    for epochs in (int(u) for u in args.epochs.split(",")):
        for algo in ("ddpn", "dqn_episode"):
            m = measure(algo, epochs, args.rounds, memory, eval_set)
            rows.append({"algo": algo, "epochs": epochs, **m})
            print(f"{algo:12} {epochs:3d} {m['without']:12.2f} {m['with']:9.2f} {m['ratio']:12.3f}x "
                  f"{m['per_target_update_ms']:21.0f}", flush=True)
    write("eval_set", {"machine": machine, "rows": rows, "rounds": args.rounds, "set": SET})


if __name__ == "__main__":
    main()
