"""What every bench script shares: threads and seeds, machine info, filled memories, the JSON.

Each ``bench/bench_*.py`` writes ``runs/bench/<name>.json`` = ``{"machine": ..., ...}`` where
``machine`` says what the figures were measured on: the CPU model and the flags that decide
speed (AVX-512, AMX, bf16), cores and nominal MHz, torch and Python versions, torch threads, and
the load (``os.getloadavg`` and the ``uptime`` line) at the start and the end of the run. This
machine is shared, so the *ratios* of variants measured side by side, alternating round by
round in one process, are the figures to trust; absolute times move with the load.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# libgomp's default wait policy spins at every barrier: with 2 threads on a 2-core machine that
# something else keeps busy, a descheduled thread makes the other spin out its time slice, and a
# Nature-CNN step took ~1 s instead of ~0.1 s (measured here at load 4-5; PASSIVE: ~0.1 s). Set
# before torch loads libgomp; OMP_WAIT_POLICY=ACTIVE in the environment restores the default.
if "torch" in sys.modules and "OMP_WAIT_POLICY" not in os.environ:
    print("bench/common.py: imported after torch, OMP_WAIT_POLICY=PASSIVE comes too late", file=sys.stderr)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from dpnlab.config import compose  # noqa: E402  (loads no torch: the contract "fast-fail", pyproject.toml)

ROOT = Path(__file__).resolve().parents[1]
OUT_DIR = ROOT / "runs" / "bench"
OBS = (84, 84, 1)          # the reacher's image
N_ACTIONS = 25             # reacher, 5 DOF
SPEED_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_fp16", "amx_bf16", "amx_tile", "amx_int8")


def setup(threads: int, seed: int = 0) -> None:
    """torch threads (intra- and inter-op), denormals flushed as a run flushes them (``flush_denormal``'s
    default, or ``BENCH_FLUSH_DENORMAL=0``) and the global seeds, before any work."""
    import torch

    from dpnlab.seeds.precision import cpu_float_mode
    torch.set_num_threads(threads)
    cpu_float_mode(os.environ.get("BENCH_FLUSH_DENORMAL", "1") != "0")
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:   # already set (torch allows it once, before any parallel work)
        pass
    torch.manual_seed(seed)
    np.random.seed(seed)


def start(threads: int, seed: int = 0) -> dict[str, Any]:
    """The preamble of an update bench: :func:`setup`, then what the figures are measured on."""
    setup(threads, seed)
    return machine_info(threads)


def bench_cfg(algo: str, *overrides: str, **learn: Any):
    """Table 1's shape (reacher 5-DOF, 84×84×1 obs, 25 actions) for ``algo``, filed under the
    experiment ``bench``; ``learn`` sets ``learn.<key>``."""
    return compose([f"algo={algo}", "task=reacher", "task.experiment=bench", *overrides,
                    *(f"learn.{k}={v}" for k, v in learn.items())])


def cpu_info() -> dict[str, Any]:
    """Model name, nominal MHz and the speed-relevant flags (AVX-512, AMX, bf16) from /proc/cpuinfo."""
    model, flags, mhz = "", set(), None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and not model:
                model = value.strip()
            elif key == "flags" and not flags:
                flags = set(value.split())
            elif key == "cpu MHz" and mhz is None:
                mhz = float(value)
    except OSError:
        pass
    return {"cpu": model or platform.processor() or "unknown", "flags": [f for f in SPEED_FLAGS if f in flags],
            "cores": os.cpu_count(), "mhz": mhz}


def peak_gflops(info: dict[str, Any], cores: int | None = None) -> dict[str, Any]:
    """Theoretical peak GFLOP/s = cores × GHz × FLOPs per cycle per core, for fp32 and bf16.

    FLOPs/cycle/core: AVX-512 FMA fp32 = 2 FMA units × 16 lanes × 2 = 64 (Xeon Scalable, ports
    0 and 5); AVX2 FMA = 2 × 8 × 2 = 32; AMX-BF16 = the tile unit's 1024 bf16 multiply-adds per
    cycle = 2048 (Intel's figure for Sapphire Rapids; reached only by large GEMMs); AVX512-BF16
    without AMX = vdpbf16ps, 2 units × 32 pairs × 2 = 128. The clock is /proc/cpuinfo's "cpu
    MHz" (a VM reports the nominal clock; all-core turbo can be higher, so these are estimates).
    """
    flags = set(info["flags"])
    n = cores or info["cores"] or 1
    ghz = (info.get("mhz") or 0) / 1000
    fp32 = 64 if "avx512f" in flags else 32 if "fma" in flags else 8
    bf16 = 2048 if "amx_bf16" in flags else 128 if "avx512_bf16" in flags else fp32
    return {"cores": n, "ghz": ghz, "fp32_flop_per_cycle_core": fp32, "bf16_flop_per_cycle_core": bf16,
            "fp32_gflops": n * ghz * fp32, "bf16_gflops": n * ghz * bf16,
            "how": "cores x nominal GHz x FLOP/cycle/core: fp32 AVX-512 2 FMA units x 16 lanes x 2 = 64; "
                   "bf16 AMX TMUL 1024 MAC/cycle = 2048 (AVX512-BF16 only: 128)"}


def load() -> dict[str, Any]:
    """The load now: os.getloadavg() and the `uptime` line."""
    try:
        up = subprocess.run(["uptime"], capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        up = ""
    return {"loadavg": list(os.getloadavg()), "uptime": up}


def machine_info(threads: int | None) -> dict[str, Any]:
    import torch
    return {**cpu_info(), "torch": torch.__version__, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "threads": threads, "python": platform.python_version(), "argv": sys.argv[1:],
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "flush_denormal": os.environ.get("BENCH_FLUSH_DENORMAL", "1") != "0",
            "load_start": load()}


def filled_memory(n: int, seed: int, obs: tuple[int, ...] = OBS, n_actions: int = N_ACTIONS):
    """A dpnlab Memory of ``n`` random transitions (uint8 images, random actions and rewards)."""
    from dpnlab.memory import Memory
    rng = np.random.default_rng(seed)
    m = Memory(n, obs)
    for _ in range(n):
        m.add(rng.integers(0, 256, obs, dtype=np.uint8), int(rng.integers(n_actions)), float(rng.normal()),
              rng.integers(0, 256, obs, dtype=np.uint8), False)
    return m


def write(name: str, payload: dict[str, Any], out: str | Path | None = None) -> Path:
    """runs/bench/<name>.json (or ``out``), with the load at the end added to ``payload["machine"]``."""
    path = Path(out) if out else OUT_DIR / f"{name}.json"
    payload.setdefault("machine", {})["load_end"] = load()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, default=str))
    print(f"wrote {path}", flush=True)
    return path


def describe(machine: dict[str, Any]) -> str:
    ld = machine["load_start"]["loadavg"]
    return (f"{machine['cpu']} ({', '.join(machine['flags'])}), {machine['cores']} cores, torch {machine['torch']}, "
            f"{machine['threads']} threads, OMP_WAIT_POLICY={machine['omp_wait_policy']}, "
            f"load {ld[0]:.2f} {ld[1]:.2f} {ld[2]:.2f}")


def dpnlab_train(overrides: list[str], metrics: tuple[str, ...]) -> dict[str, Any]:
    """``dpnlab train <overrides>`` in a subprocess, in a temporary folder with its own MLflow store.

    Returns the process wall time and, per training run (sweep parents left out), its seed,
    status, start/end (ms), params and the histories of ``metrics`` as (step, timestamp ms,
    value) lists. A non-zero exit raises with the command's last output."""
    import tempfile

    from mlflow.tracking import MlflowClient
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        uri = f"sqlite:///{tmp}/mlflow.db"
        cmd = [str(Path(sys.executable).with_name("dpnlab")), "train", *overrides, f"tracking.uri={uri}"]
        print("  $", " ".join(cmd[1:]), flush=True)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"exit {proc.returncode}: {' '.join(cmd[1:])}\n{(proc.stdout + proc.stderr)[-3000:]}")
        client = MlflowClient(tracking_uri=uri)
        runs = []
        for exp in client.search_experiments():
            for run in client.search_runs([exp.experiment_id]):
                if run.data.tags.get("dpnlab.kind") == "sweep":
                    continue
                hist = {m: sorted((h.step, h.timestamp, h.value) for h in client.get_metric_history(run.info.run_id, m))
                        for m in metrics}
                runs.append({"seed": int(run.data.params.get("seed", -1)), "status": run.info.status,
                             "start_ms": run.info.start_time, "end_ms": run.info.end_time,
                             "params": dict(run.data.params), "metrics": hist})
    runs.sort(key=lambda r: r["seed"])
    return {"command": cmd[1:-1], "process_wall_s": wall, "runs": runs}
