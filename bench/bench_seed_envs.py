"""S cloth envs stepped in lockstep (``dpnlab.seeds.envs.SeedEnvs``): in-process vs one worker each.

Run: ``python bench/bench_seed_envs.py [--task handkerchief] [--sizes 1,2,5] [--steps 6]
[--rounds 3]``. For each S, both pools are built once (their start time is reported apart),
then ``--rounds`` rounds alternate which mode goes first; a round is a reset of all S envs
(seeds differ per env and round) and ``--steps`` lockstep steps with random actions. Reported
per S and mode: env steps per second (S x steps / wall of the round, median over rounds) and
the ratio processes / in-process. The ideal ratio is min(S, free cores); a process pays a
pickle round trip per step (~0.1 ms for an 84x84 frame), negligible beside a cloth step.

Writes ``runs/bench/seed_envs.json``: the numbers per round, the machine (cores, affinity,
load average before and after, platform, MUJOCO_GL) and ``--note`` (say there whether the
machine was busy). Worker env_fns are ``functools.partial(gym.make, ...)`` like
``dpnlab.envs.make_env`` builds them, without importing torch in the workers.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from dpnlab.seeds.envs import SeedEnvs, wants_processes  # noqa: E402


def env_fn(task: str, steps: int):
    from dpnlab.config import compose

    cfg = compose([f"task={task}", "threads=1", f"learn.steps={steps}"])
    return functools.partial(gym.make, "dpnlab_tasks:" + cfg.task.env_id, max_episode_steps=cfg.learn.steps,
                             disable_env_checker=True, **cfg.task.kwargs)


def one_round(envs: SeedEnvs, steps: int, seed: int, n_actions: int) -> float:
    rng = np.random.default_rng(seed)
    t = time.perf_counter()
    envs.reset([seed * 100 + i for i in range(envs.n)])
    for _ in range(steps):
        envs.step([int(a) for a in rng.integers(n_actions, size=envs.n)])
    return time.perf_counter() - t


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", ""), "loadavg_before": list(os.getloadavg())}
    if hasattr(os, "sched_getaffinity"):
        info["affinity_cores"] = len(os.sched_getaffinity(0))
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    info["gymnasium"] = gym.__version__
    return info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="handkerchief", help="handkerchief, tshirt or reacher")
    ap.add_argument("--sizes", default="1,2,5", help="values of S, comma separated")
    ap.add_argument("--steps", type=int, default=6, help="lockstep steps per round (after a reset)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--note", default="", help="free text stored in the json (e.g. machine busy)")
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench" / "seed_envs.json"))
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    fn = env_fn(args.task, max(args.steps, 1))
    probe = fn()
    n_actions, wants = int(probe.action_space.n), wants_processes(probe)
    probe.close()
    info = machine()
    print(f"{args.task}: wants_processes={wants}, {info.get('affinity_cores', info['cpu_count'])} cores, "
          f"load {info['loadavg_before'][0]:.1f}, {args.steps} steps x {args.rounds} rounds")
    print(f"{'S':>3} {'in-process':>14} {'processes':>14} {'ratio':>7}  start (in / proc)")
    rows = []
    for s in sizes:
        pools, start = {}, {}
        for mode in ("in-process", "processes"):
            t = time.perf_counter()
            pools[mode] = SeedEnvs([fn] * s, processes=mode == "processes")
            start[mode] = time.perf_counter() - t
        walls = {"in-process": [], "processes": []}
        try:
            for r in range(args.rounds):
                order = ("in-process", "processes") if r % 2 == 0 else ("processes", "in-process")
                for mode in order:
                    walls[mode].append(one_round(pools[mode], args.steps, r, n_actions))
        finally:
            for p in pools.values():
                p.close()
        rate = {m: s * args.steps / float(np.median(w)) for m, w in walls.items()}
        ratio = rate["processes"] / rate["in-process"]
        rows.append({"S": s, "steps_per_s": rate, "ratio": ratio, "round_wall_s": walls,
                     "start_s": start})
        print(f"{s:>3} {rate['in-process']:>10.2f} st/s {rate['processes']:>10.2f} st/s {ratio:>6.2f}x"
              f"  {start['in-process']:.1f} s / {start['processes']:.1f} s")
    info["loadavg_after"] = list(os.getloadavg())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"bench": "seed_envs", "task": args.task, "steps": args.steps,
                               "rounds": args.rounds, "note": args.note, "machine": info,
                               "rows": rows, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
