"""Peak memory of a training process, a 5-seed group and a 2-job joblib sweep.

Each command runs in a fresh temporary directory (its ``runs/`` — MLflow store, artifacts,
checkpoints — lands there, not in the repository) and is measured two ways:

* ``maxrss_mb``: ``os.wait4``'s ``ru_maxrss`` for the command's process — the largest resident
  set of that process and of every descendant it waited for (a *maximum*, not a sum: for a
  sweep it is the biggest single process);
* ``peak_tree_rss_mb`` / ``peak_tree_pss_mb``: the process and all its descendants sampled every
  0.1 s from /proc, RSS summed (counts shared pages once per process: an over-estimate) and PSS
  summed (shared pages split between their users: what the tree costs the machine), the peak.

Commands (``--cases``, default all that can run): ``train`` = ``dpnlab train experiment=smoke``;
``group5`` = the same with ``seeds=[0,1,2,3,4]`` (needs the ``seeds:`` commit: skipped before);
``sweep2`` = ``dpnlab sweep experiment=smoke seed=0,1 hydra/launcher=joblib
hydra.launcher.n_jobs=2 threads=1``. psutil is not a dependency: /proc is read directly (Linux).
→ runs/bench/memory.json

Run: ``python bench/bench_memory.py [--cases train,group5,sweep2]`` (about a minute each on 2 busy cores).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before anything loads libgomp)
from common import ROOT, describe, machine_info, write

DPNLAB = str(Path(sys.executable).with_name("dpnlab"))
CASES = {
    "train": ["train", "experiment=smoke"],
    "group5": ["train", "experiment=smoke", "seeds=[0,1,2,3,4]"],
    "sweep2": ["sweep", "experiment=smoke", "seed=0,1", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
               "threads=1"],
}
NEEDS_SEEDS = {"group5"}


def seeds_committed() -> bool:
    """True once the lead's `seeds:` commit (dpnlab train seeds=[...]) is in the history."""
    log = subprocess.run(["git", "log", "--format=%s"], cwd=ROOT, capture_output=True, text=True).stdout
    return any(line.startswith("seeds:") for line in log.splitlines())


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d.name))
    return kids


def _tree(pid: int) -> list[int]:
    kids, out, todo = _children(), [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(kids.get(p, []))
    return out


def _kb(path: Path, key: str) -> int:
    try:
        for line in path.read_text().splitlines():
            if line.startswith(key):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


class TreeSampler(threading.Thread):
    """Peak summed RSS and PSS of a process tree, sampled every ``interval`` seconds."""

    def __init__(self, pid: int, interval: float = 0.1):
        super().__init__(daemon=True)
        self.pid, self.interval = pid, interval
        self.peak_rss_kb = self.peak_pss_kb = self.peak_procs = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            pids = _tree(self.pid)
            rss = sum(_kb(Path(f"/proc/{p}/status"), "VmRSS:") for p in pids)
            pss = sum(_kb(Path(f"/proc/{p}/smaps_rollup"), "Pss:") for p in pids)
            self.peak_rss_kb, self.peak_pss_kb = max(self.peak_rss_kb, rss), max(self.peak_pss_kb, pss)
            self.peak_procs = max(self.peak_procs, len(pids))
            self.stop.wait(self.interval)


def measure(name: str, args: list[str], timeout: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix=f"bench_memory_{name}_") as tmp:
        cmd = [DPNLAB, *args]
        print(f"== {name}: {' '.join(cmd[1:])}  (cwd {tmp})", flush=True)
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        sampler = TreeSampler(proc.pid)
        sampler.start()
        out: list[str] = []
        reader = threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True)   # type: ignore[arg-type]
        reader.start()
        deadline = time.monotonic() + timeout
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                proc.kill()
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        sampler.stop.set()
        sampler.join()
        reader.join(timeout=10)
        rc = os.waitstatus_to_exitcode(status)
        proc.returncode = rc
        row = {"case": name, "command": ["dpnlab", *args], "returncode": rc, "wall_s": wall,
               "maxrss_mb": usage.ru_maxrss / 1024, "peak_tree_rss_mb": sampler.peak_rss_kb / 1024,
               "peak_tree_pss_mb": sampler.peak_pss_kb / 1024, "peak_processes": sampler.peak_procs}
        if rc != 0:
            row["output_tail"] = "".join(out)[-3000:]
        print(f"   rc {rc}, {wall:.0f} s: maxrss {row['maxrss_mb']:.0f} MB, "
              f"tree peak RSS {row['peak_tree_rss_mb']:.0f} MB, PSS {row['peak_tree_pss_mb']:.0f} MB, "
              f"{row['peak_processes']} processes", flush=True)
        return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(CASES), help=f"any of {', '.join(CASES)}")
    ap.add_argument("--timeout", type=float, default=600, help="seconds per command")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    machine = machine_info(None)
    print(describe(machine), flush=True)
    have_seeds = seeds_committed()
    results, skipped = [], {}
    for name in args.cases.split(","):
        if name in NEEDS_SEEDS and not have_seeds:
            skipped[name] = "no 'seeds:' commit in git log yet (dpnlab train seeds=[...])"
            print(f"== {name}: skipped ({skipped[name]})", flush=True)
            continue
        results.append(measure(name, CASES[name], args.timeout))
    write("memory", {"machine": machine, "settings": {
        "note": "maxrss = os.wait4 ru_maxrss of the command (max over it and the descendants it reaped); "
                "tree = the command and all descendants, /proc sampled every 0.1 s, summed; cwd = a temp dir"},
        "results": results, "skipped": skipped}, args.out)
    if any(r["returncode"] != 0 for r in results):
        sys.exit(1)


if __name__ == "__main__":
    main()
