"""The real loop against the bench, three figures side by side in one run: a bare gradient
step, ``Agent.update``, and the same updates inside ``dpnlab train``.

For each task (``--tasks``; the reacher's 84×84×1 image, the handkerchief's 84×84×3), DDPN at
Table 1/2's shape with U = ``--epochs``, for ``--iterations`` iterations (D fills up over the
first three: 150, 300, 450 transitions), in one process:

1. **bare step**: the agent's gradient step (forward, loss, backward, fused Adam) on one fixed
   minibatch of 32, repeated as many times as an iteration has gradient steps;
2. **Agent.update**: UpdatePNetwork(θ, θ⁻, D, N) on memories of exactly the sizes D has after
   each of the iteration's M episodes (random transitions): the same number and sizes of
   minibatches as the real iteration, the teaching signals and Eq. 18's backups included;
3. **inside dpnlab train**: the real command for the same iterations, read from its MLflow
   store: ``time/update_s`` (the updates alone) and the iteration's wall time less its env
   time (``time/env_s`` + ``time/eval_env_s``, the training episodes' and the greedy
   evaluation's: the simulator's share, which is not the loop's): the updates plus everything
   else that is ours (acting, the metrics' passes over D, the checkpoint, the store, the
   progress display).

Printed per iteration (the first pays the first-call warm-up and is shown, not used): ms per
gradient step of each and the ratios 3/2 (the target: ≤ 1.1×) and 2/1. Figures 1 and 2
are measured before and after 3 and averaged, so a change of load shows as their spread.

Run: ``python bench/bench_loop.py [--tasks reacher,handkerchief] [--iterations 4] [--epochs 4]
[--threads 2]`` → runs/bench/loop.json
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
import torch
from common import describe, dpnlab_train, filled_memory, start, write

from dpnlab.agents import agent_class
from dpnlab.config import compose
from dpnlab.envs import make_env

METRICS = ("time/update_s", "time/env_s", "time/eval_env_s")


def memory_sizes(learn, iterations: int) -> list[list[int]]:
    """|D| at each episode's update, per iteration (D holds the newest E transitions)."""
    out, samples = [], 0
    for _ in range(iterations):
        sizes = []
        for _ in range(learn.episodes):
            samples += learn.steps
            sizes.append(min(samples, learn.memory))
        out.append(sizes)
    return out


def grad_steps(learn, sizes: list[int]) -> int:
    return sum(learn.target_updates * learn.epochs * math.ceil(d / learn.batch_size) for d in sizes)


def shape_of(cfg) -> tuple[tuple[int, ...], int]:
    env = make_env(cfg)
    try:
        return tuple(env.observation_space.shape), int(env.action_space.n)
    finally:
        env.close()


def agent_of(cfg, obs, n_actions):
    return agent_class(cfg.algo.family)(cfg, obs, n_actions, torch.device("cpu"), cfg.total_steps)


def bare_steps(cfg, obs, n_actions, steps: int) -> float:
    """Seconds for ``steps`` gradient steps on one fixed minibatch of 32 (signals computed once)."""
    agent = agent_of(cfg, obs, n_actions)
    batch = filled_memory(cfg.learn.batch_size, seed=1, obs=obs, n_actions=n_actions).all()
    y = agent.teaching_signal(batch)
    agent.descend(batch, y)   # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        agent.descend(batch, y)
    return time.perf_counter() - t0


def updates(cfg, obs, n_actions, sizes: list[list[int]]) -> list[float]:
    """Seconds of Agent.update per iteration, on memories of the real sizes (one agent throughout)."""
    agent = agent_of(cfg, obs, n_actions)
    pool = filled_memory(cfg.learn.memory, seed=2, obs=obs, n_actions=n_actions)
    out = []
    for it in sizes:
        total = 0.0
        for d in it:
            mem = pool if d == cfg.learn.memory else _first(pool, d, obs)
            t0 = time.perf_counter()
            agent.update(mem, cfg.learn.target_updates)
            total += time.perf_counter() - t0
        out.append(total)
    return out


def _first(pool, d: int, obs):
    from dpnlab.memory import Memory
    m = Memory(d, obs)
    m.extend(pool.all().index(torch.arange(d)))
    return m


def inside_train(task: str, iterations: int, epochs: int, threads: int) -> dict[str, list[float]]:
    res = dpnlab_train([f"task={task}", "algo=ddpn", "seed=0", f"iterations={iterations}", f"learn.epochs={epochs}",
                        f"threads={threads}", "tracking.experiment=bench_loop"], METRICS)
    (run,) = res["runs"]
    ends = [h[1] for h in run["metrics"]["time/update_s"]]
    walls = [(b - a) / 1000 for a, b in zip([run["start_ms"], *ends], ends)]
    env = [a[2] + b[2] for a, b in zip(run["metrics"]["time/env_s"], run["metrics"]["time/eval_env_s"])]
    return {"wall_s": walls, "update_s": [h[2] for h in run["metrics"]["time/update_s"]],
            "env_s": env, "process_wall_s": res["process_wall_s"]}


def measure_task(task: str, iterations: int, epochs: int, threads: int) -> dict[str, Any]:
    cfg = compose([f"task={task}", "algo=ddpn", "seed=0", f"iterations={iterations}", f"learn.epochs={epochs}",
                   f"threads={threads}", "task.experiment=bench"])
    obs, n_actions = shape_of(cfg)
    sizes = memory_sizes(cfg.learn, iterations)
    steps = [grad_steps(cfg.learn, s) for s in sizes]
    per_step_bare = []
    upd = []
    train = None
    for phase in ("before", "train", "after"):
        if phase == "train":
            train = inside_train(task, iterations, epochs, threads)
            continue
        per_step_bare.append(bare_steps(cfg, obs, n_actions, steps[-1]) / steps[-1])
        upd.append(updates(cfg, obs, n_actions, sizes))
    bare = sum(per_step_bare) / 2
    rows = []
    for i in range(iterations):
        u = (upd[0][i] + upd[1][i]) / 2
        ours = train["wall_s"][i] - train["env_s"][i]
        rows.append({"iteration": i + 1, "memory_sizes": sizes[i], "grad_steps": steps[i],
                     "bare_ms": 1000 * bare, "update_ms": 1000 * u / steps[i],
                     "update_ms_spread": [1000 * upd[0][i] / steps[i], 1000 * upd[1][i] / steps[i]],
                     "train_update_ms": 1000 * train["update_s"][i] / steps[i],
                     "train_all_but_env_ms": 1000 * ours / steps[i],
                     "train_env_s": train["env_s"][i], "train_wall_s": train["wall_s"][i],
                     "ratio_train_update_to_update": train["update_s"][i] / u,
                     "ratio_train_to_update": ours / u, "ratio_update_to_bare": u / (bare * steps[i])})
    return {"task": task, "obs": obs, "n_actions": n_actions, "epochs": epochs, "threads": threads,
            "bare_ms_spread": [1000 * x for x in per_step_bare], "rows": rows, "train": train}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="reacher,handkerchief")
    ap.add_argument("--iterations", type=int, default=4, help="iterations measured (D is full from the 4th)")
    ap.add_argument("--epochs", type=int, default=4, help="U of the measured runs (Table 1: 80, Table 2: 40)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="tiny setting: checks the script works")
    args = ap.parse_args()
    if args.quick:
        args.tasks, args.iterations, args.epochs = "reacher", 2, 1
    machine = start(args.threads)
    print(describe(machine), flush=True)
    out: dict[str, Any] = {"machine": machine, "tasks": []}
    for task in args.tasks.split(","):
        res = measure_task(task, args.iterations, args.epochs, args.threads)
        out["tasks"].append(res)
        print(f"{task} {res['obs']} DDPN, U={args.epochs}, threads={args.threads}: ms per gradient step")
        print(f"{'it':>3} {'|D| at the updates':>22} {'steps':>6} {'bare':>6} {'update':>7} {'train upd':>9} "
              f"{'train all':>9} {'env s':>6} {'train/update':>12} {'update/bare':>11}")
        for r in res["rows"]:
            print(f"{r['iteration']:>3} {str(r['memory_sizes']):>22} {r['grad_steps']:>6} {r['bare_ms']:6.1f} "
                  f"{r['update_ms']:7.1f} {r['train_update_ms']:9.1f} {r['train_all_but_env_ms']:9.1f} "
                  f"{r['train_env_s']:6.1f} {r['ratio_train_to_update']:11.2f}x {r['ratio_update_to_bare']:10.2f}x"
                  + ("  (warm-up)" if r["iteration"] == 1 else ""), flush=True)
        write("loop_partial", out)
    write(f"loop{'_quick' if args.quick else ''}", out)


if __name__ == "__main__":
    main()
