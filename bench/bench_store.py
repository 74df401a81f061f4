"""A fresh MLflow store: MLflow's own migrations vs dpnlab's schema template, side by side.

Every new working directory (a user's first run there, every CLI test) starts a new sqlite store.
MLflow creates one by running its schema migrations; dpnlab copies an empty migrated schema built
once per MLflow version (dpnlab.store.sqlite_store.schema_template). Measured, alternating in one run:

- ``open_store`` alone, in this process, on a new file: ``DPNLAB_CACHE_DIR=off`` (MLflow migrates)
  vs a warm cache (the copy);
- the whole command a user (or a test) runs in a new folder, ``dpnlab train experiment=smoke
  iterations=1 threads=1``, as a subprocess, the same two ways.

Printed: the medians and their ratio (template / migrations).

Run: ``python bench/bench_store.py [--rounds 3]`` → runs/bench/store.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
from common import describe, machine_info, write

from dpnlab.store import tracking


def open_once(cache: str) -> float:
    with tempfile.TemporaryDirectory(prefix="bench_store_") as tmp:
        os.environ["DPNLAB_CACHE_DIR"] = cache
        t0 = time.perf_counter()
        tracking.open_store(f"sqlite:///{tmp}/mlflow.db").get_experiment("0")
        return time.perf_counter() - t0


def train_once(cache: str) -> float:
    with tempfile.TemporaryDirectory(prefix="bench_store_train_") as tmp:
        cmd = [str(Path(sys.executable).with_name("dpnlab")), "train", "experiment=smoke", "iterations=1",
               "threads=1"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=tmp, env=os.environ | {"DPNLAB_CACHE_DIR": cache}, capture_output=True,
                              text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"exit {proc.returncode}: {(proc.stdout + proc.stderr)[-2000:]}")
        return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    machine = machine_info(threads=1)
    print(describe(machine), flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_store_cache_") as cache:
        open_once(cache)                                   # builds the template (not timed)
        times: dict[str, list[float]] = {k: [] for k in ("open_migrations", "open_template",
                                                          "train_migrations", "train_template")}
        for r in range(args.rounds):                       # alternating: both see the same load
            times["open_migrations"].append(open_once("off"))
            times["open_template"].append(open_once(cache))
            times["train_migrations"].append(train_once("off"))
            times["train_template"].append(train_once(cache))
            print(f"  round {r + 1}: " + ", ".join(f"{k} {v[-1]:.2f}s" for k, v in times.items()), flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    ratios = {"open_store": med["open_template"] / med["open_migrations"],
              "smoke_train": med["train_template"] / med["train_migrations"]}
    print(f"open_store on a new file: migrations {med['open_migrations']:.2f}s, template {med['open_template']:.3f}s"
          f" = {ratios['open_store']:.3f}x")
    print(f"dpnlab train experiment=smoke iterations=1 in a new folder: migrations {med['train_migrations']:.1f}s,"
          f" template {med['train_template']:.1f}s = {ratios['smoke_train']:.2f}x")
    write("store", {"machine": machine, "rounds": args.rounds, "seconds": times, "median_s": med, "ratio": ratios})


if __name__ == "__main__":
    main()
