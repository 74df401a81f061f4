"""A group's seeds on both cores: S seeds one after another vs side by side, against one seed.

The real command, ``dpnlab train task=<task> algo=ddpn`` on a short Table-1-shaped run
(``--iterations`` iterations at U = ``--epochs``; D is full from iteration 4 on), three variants
measured one after another in one bench run, each with ``threads=<--threads>``:

- one seed (``seed=0``): its torch ops on ``threads`` threads;
- S seeds, ``learn.parallel_seeds=1``: every update on ``threads`` threads, seed after seed
  (what a group did before learn.parallel_seeds);
- S seeds, ``learn.parallel_seeds=auto``: ``min(S, threads)`` seeds updated at once, one torch
  thread each (:class:`dpnlab.seeds.threads.SeedThreads`).

Printed: the wall time of the iterations (process wall minus start-up: from the first run's
start to the last iteration's end in the store) and of the whole process, and their ratios to
one seed. The target on a 2-core machine: 4 seeds ≤ 2.5× one seed.

Run: ``python bench/bench_seeds.py [--task reacher] [--seeds 4] [--iterations 4] [--epochs 4]
[--threads 2] [--rounds 1] [--no-serial] [--out NAME]`` → runs/bench/seeds_<task>.json
"""

from __future__ import annotations

import argparse
from typing import Any

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
from common import describe, dpnlab_train, machine_info, write

METRICS = ("time/update_s", "time/env_s")


def measure(task: str, seeds: int, parallel: str, iterations: int, epochs: int, threads: int) -> dict[str, Any]:
    who = ["seed=0"] if seeds == 1 else [f"seeds=[{','.join(map(str, range(seeds)))}]"]
    res = dpnlab_train([f"task={task}", "algo=ddpn", *who, f"learn.parallel_seeds={parallel}",
                        f"iterations={iterations}", f"learn.epochs={epochs}", f"threads={threads}",
                        "tracking.experiment=bench_seeds"], METRICS)
    runs = res["runs"]
    if len(runs) != seeds or any(r["status"] != "FINISHED" for r in runs):
        raise RuntimeError(f"expected {seeds} FINISHED runs, got {[(r['seed'], r['status']) for r in runs]}")
    start = min(r["start_ms"] for r in runs)
    end = max(h[1] for r in runs for h in r["metrics"]["time/update_s"])
    return {"seeds": seeds, "parallel_seeds": parallel, "process_wall_s": res["process_wall_s"],
            "iterations_wall_s": (end - start) / 1000,
            "update_s": sum(h[2] for r in runs for h in r["metrics"]["time/update_s"]),
            "env_s": sum(h[2] for r in runs for h in r["metrics"]["time/env_s"]), "command": res["command"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="reacher")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--iterations", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1, help="rounds of the three variants (alternating order)")
    ap.add_argument("--quick", action="store_true", help="tiny setting: checks the script works")
    ap.add_argument("--no-serial", action="store_true",
                    help="leave out the seed-after-seed variant (the slowest): one seed vs side by side only")
    ap.add_argument("--out", default=None, help="name of the JSON (default seeds_<task>)")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.iterations, args.epochs = 2, 1, 1
    machine = machine_info(args.threads)
    print(describe(machine), flush=True)
    print(f"{args.task} DDPN, {args.iterations} iterations at U={args.epochs}, threads={args.threads}", flush=True)
    variants = [(1, "1"), (args.seeds, "1"), (args.seeds, "auto")]
    if args.no_serial:
        variants.remove((args.seeds, "1"))
    rows: list[dict[str, Any]] = []
    for r in range(args.rounds):
        for seeds, parallel in (variants if r % 2 == 0 else variants[::-1]):
            row = measure(args.task, seeds, parallel, args.iterations, args.epochs, args.threads)
            row["round"] = r
            rows.append(row)
            print(f"S={seeds} parallel_seeds={parallel}: iterations {row['iterations_wall_s']:.1f} s, process "
                  f"{row['process_wall_s']:.1f} s (update {row['update_s']:.1f} s summed over seeds)", flush=True)
    summary = []
    for seeds, parallel in variants:
        mine = [x for x in rows if x["seeds"] == seeds and x["parallel_seeds"] == parallel]
        summary.append({"seeds": seeds, "parallel_seeds": parallel,
                        "iterations_wall_s": min(x["iterations_wall_s"] for x in mine),
                        "process_wall_s": min(x["process_wall_s"] for x in mine)})
    one = summary[0]
    for s in summary:
        s["ratio_iterations"] = s["iterations_wall_s"] / one["iterations_wall_s"]
        s["ratio_process"] = s["process_wall_s"] / one["process_wall_s"]
        print(f"S={s['seeds']} parallel_seeds={s['parallel_seeds']}: {s['ratio_iterations']:.2f}x one seed's "
              f"iterations ({s['ratio_process']:.2f}x its process)", flush=True)
    write(args.out or f"seeds_{args.task}{'_quick' if args.quick else ''}",
          {"machine": machine, "task": args.task, "iterations": args.iterations, "epochs": args.epochs,
           "rows": rows, "summary": summary, "target": "S=4 <= 2.5x one seed (2 cores)"})


if __name__ == "__main__":
    main()
