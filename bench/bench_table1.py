"""Wall time of a paper-budget DDPN run for 1 seed and for S seeds together, from measured iterations.

A full Table-1 run (16 iterations, U=80) is about an hour per seed on 2 cores, so this bench
does not run one: it runs the real command, ``dpnlab train task=<task> algo=ddpn`` (``seed=0``,
or ``seeds=[0..S-1]`` with ``learn.stack=<stack>``), for the first ``--iterations`` iterations at
``--epochs`` U (D fills up at iteration 3: E=450 = 3 × M·T), reads every run's per-iteration
``time/update_s`` and the iteration ends' timestamps from its MLflow store, and extrapolates:

- gradient work. An episode's UpdatePNetwork is N sub-problems of U epochs over D, i.e.
  G = N·U·|D| sample-gradients (|D| = min(samples so far, E)), plus per sub-problem a few
  forward passes over D that do not grow with U (the teaching signals, Eq. 18's backup):
  F = N·|D|. Each variant runs at two U (``--epochs 2,8``) and the group's update seconds per
  iteration (the sum over its seeds) are fitted as b·G + c·F by least squares on iterations
  2.. (iteration 1 pays the first-call warm-up). ``--check`` tests the fit: one iteration of
  one seed at the task's own U, measured against b·G + c·F.
- the rest of an iteration (env steps, the greedy eval, metrics, checkpoint, logging) =
  iteration wall − update; iterations past the measured ones take the last measured one's.
- start-up (process, store, envs) = process wall − the iterations' walls.

total(S) = start-up + Σ_16 rest + S·(b·ΣG + c·ΣF) over the 16 iterations at the task's U.
Reported per variant, with the ratio to S=1: the target is ≤ 2× for S=5 (Table-1 DDPN, 5-DOF reacher, 2 cores).

Run: ``python bench/bench_table1.py [--task reacher|handkerchief] [--sizes 1,5]
[--stacks off,grouped] [--iterations 3] [--epochs 2,8] [--threads 2] [--check]``. The cloth
tasks step their envs in one worker process per seed (``dpnlab.seeds.envs``) when S > 1.
→ runs/bench/table1_<task>.json
"""

from __future__ import annotations

import argparse
import statistics
from typing import Any

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
from common import describe, dpnlab_train, machine_info, write

from dpnlab.config import compose

METRICS = ("time/update_s", "time/env_s", "eval/avg_reward")


def passes(learn, iterations: int) -> list[int]:
    """F per iteration for one seed: Σ over its M episodes of N·|D| (one pass over D per sub-problem)."""
    out, samples = [], 0
    for _ in range(iterations):
        f = 0
        for _ in range(learn.episodes):
            samples += learn.steps
            f += learn.target_updates * min(samples, learn.memory)
        out.append(f)
    return out


def measure(task: str, seeds: int, stack: str, iterations: int, epochs: int, threads: int) -> dict[str, Any]:
    """The real command for ``iterations`` iterations; per-iteration walls and update times."""
    who = ["seed=0"] if seeds == 1 else [f"seeds=[{','.join(map(str, range(seeds)))}]", f"learn.stack={stack}"]
    res = dpnlab_train([f"task={task}", "algo=ddpn", *who, f"iterations={iterations}", f"learn.epochs={epochs}",
                        f"threads={threads}", "tracking.experiment=bench_table1"], METRICS)
    runs = res["runs"]
    if len(runs) != seeds or any(r["status"] != "FINISHED" for r in runs):
        raise RuntimeError(f"expected {seeds} FINISHED runs, got {[(r['seed'], r['status']) for r in runs]}")
    ends = [max(r["metrics"]["time/update_s"][i][1] for r in runs) for i in range(iterations)]
    start = min(r["start_ms"] for r in runs)
    walls = [(b - a) / 1000 for a, b in zip([start, *ends], ends)]
    update = [sum(r["metrics"]["time/update_s"][i][2] for r in runs) for i in range(iterations)]
    env = [sum(r["metrics"]["time/env_s"][i][2] for r in runs) for i in range(iterations)]
    return {"seeds": seeds, "stack": stack if seeds > 1 else "single run", "epochs": epochs, "command": res["command"],
            "process_wall_s": res["process_wall_s"], "iteration_wall_s": walls, "update_s": update, "env_s": env,
            "startup_s": res["process_wall_s"] - sum(walls),
            "final_eval": [r["metrics"]["eval/avg_reward"][-1][2] for r in runs]}


def fit(rows: list[dict[str, Any]], learn) -> tuple[float, float]:
    """(b, c): the group's update seconds ≈ b·G + c·F (per seed, × S), least squares on iterations 2.."""
    import numpy as np
    a, y = [], []
    for row in rows:
        f = passes(learn, len(row["update_s"]))
        for i in range(1, len(f)):
            a.append([row["seeds"] * row["epochs"] * f[i], row["seeds"] * f[i]])
            y.append(row["update_s"][i])
    (b, c), *_ = np.linalg.lstsq(np.array(a, float), np.array(y, float), rcond=None)
    return float(b), float(c)


def extrapolate(rows: list[dict[str, Any]], learn, full_iterations: int) -> dict[str, Any]:
    """The full run of one variant from its runs at several U (module docstring)."""
    b, c = fit(rows, learn)
    last = max(rows, key=lambda r: r["epochs"])
    n, s = len(last["update_s"]), last["seeds"]
    rest = [w - u for w, u in zip(last["iteration_wall_s"], last["update_s"])]
    rest_full = sum(rest) + rest[-1] * max(full_iterations - n, 0)
    f_full = s * sum(passes(learn, full_iterations))
    update_full = b * learn.epochs * f_full + c * f_full
    startup = statistics.mean(r["startup_s"] for r in rows)
    total = startup + rest_full + update_full
    return {"s_per_sample_gradient": b, "s_per_pass_sample": c, "sample_gradients_per_s": 1 / b,
            "sample_gradients": learn.epochs * f_full, "update_s": update_full, "rest_s": rest_full,
            "startup_s": startup, "total_s": total, "total_h": total / 3600}


def check_u(task: str, learn, threads: int, b: float, c: float) -> dict[str, Any]:
    """One iteration of one seed at the task's own U: measured update vs b·G + c·F."""
    row = measure(task, 1, "off", 1, learn.epochs, threads)
    f = passes(learn, 1)[0]
    predicted = b * learn.epochs * f + c * f
    return {"epochs": learn.epochs, "measured_update_s": row["update_s"][0], "sample_gradients": learn.epochs * f,
            "predicted_update_s": predicted, "ratio_predicted_to_measured": predicted / row["update_s"][0],
            "iteration_wall_s": row["iteration_wall_s"][0], "note": "iteration 1 includes the warm-up"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="reacher")
    ap.add_argument("--sizes", default="1,5", help="comma-separated S (1 = a plain single run)")
    ap.add_argument("--stacks", default="off,grouped", help="learn.stack variants for S > 1")
    ap.add_argument("--iterations", type=int, default=3, help="measured iterations (D is full at the 3rd's end)")
    ap.add_argument("--epochs", default="2,8", help="the U values of the measured runs (at least two)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--check", action="store_true", help="also one iteration at the task's U (validates b)")
    ap.add_argument("--quick", action="store_true", help="tiny setting: checks the script works")
    args = ap.parse_args()
    if args.quick:
        args.iterations, args.epochs, args.sizes, args.stacks = 2, "1,2", "1,2", "off"
    args.epochs = [int(u) for u in args.epochs.split(",")]
    cfg = compose([f"task={args.task}", "algo=ddpn"])
    learn = cfg.learn
    machine = machine_info(args.threads)
    print(describe(machine), flush=True)
    print(f"{args.task}: full run = {cfg.iterations} iterations, M={learn.episodes}, T={learn.steps}, "
          f"E={learn.memory}, N={learn.target_updates}, U={learn.epochs}; measured: {args.iterations} "
          f"iterations at U={args.epochs}", flush=True)
    variants, rows = [], []
    for s in (int(x) for x in args.sizes.split(",")):
        for stack in (args.stacks.split(",") if s > 1 else ["off"]):
            runs = []
            for u in args.epochs:
                row = measure(args.task, s, stack, args.iterations, u, args.threads)
                runs.append(row)
                print(f"S={s} {row['stack']} U={u}: iterations {[round(w) for w in row['iteration_wall_s']]} s "
                      f"(update {[round(x) for x in row['update_s']]} s), start-up {row['startup_s']:.0f} s",
                      flush=True)
                rows.append(row)
                write(f"table1_{args.task}{'_quick' if args.quick else ''}_partial", {"machine": machine, "rows": rows})
            full = extrapolate(runs, learn, cfg.iterations)
            variants.append({"seeds": s, "stack": runs[0]["stack"], "full": full})
            print(f"S={s} {runs[0]['stack']}: {full['sample_gradients_per_s']:.0f} sample-gradients/s → full run ≈ "
                  f"{full['total_s'] / 60:.0f} min (update {full['update_s'] / 60:.0f}, rest "
                  f"{full['rest_s'] / 60:.1f}, start-up {full['startup_s']:.0f} s)", flush=True)
    one = next((v for v in variants if v["seeds"] == 1), None)
    if one:
        for r in variants:
            r["ratio_to_one_seed"] = r["full"]["total_s"] / one["full"]["total_s"]
            print(f"S={r['seeds']} {r['stack']}: {r['ratio_to_one_seed']:.2f}x the wall time of one seed "
                  f"(per seed {r['ratio_to_one_seed'] / r['seeds']:.2f}x)", flush=True)
    out: dict[str, Any] = {"machine": machine, "task": args.task, "variants": variants, "rows": rows,
                           "full": {"iterations": cfg.iterations, "epochs": learn.epochs},
                           "measured": {"iterations": args.iterations, "epochs": args.epochs},
                           "how": "extrapolated from measured iterations (module docstring); not a full run"}
    if args.check and one:
        out["check"] = check_u(args.task, learn, args.threads, one["full"]["s_per_sample_gradient"],
                               one["full"]["s_per_pass_sample"])
        c = out["check"]
        print(f"check at U={c['epochs']}: measured update {c['measured_update_s']:.0f} s, predicted "
              f"{c['predicted_update_s']:.0f} s ({c['ratio_predicted_to_measured']:.2f}x)", flush=True)
    write(f"table1_{args.task}{'_quick' if args.quick else ''}", out)


if __name__ == "__main__":
    main()
