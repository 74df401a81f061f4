"""What the commands share: the one-line error exit, the output files of a job, Hydra's run info.

Each command lives in its own module of this package; ``dpnlab.cli`` only parses and dispatches.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from hydra.core.hydra_config import HydraConfig

SUMMARY = "summary.json"   # a job's result, in its output dir (read by the sweep table)
JOB = "job.json"           # written at a job's start: its MLflow run id (to mark killed jobs)


class JobState:
    """Set once a Hydra job function is entered: tells override errors (before) from job errors."""
    started = False


def fail(msg: str, code: int = 2) -> None:
    print(f"dpnlab: error: {msg}", file=sys.stderr)
    raise SystemExit(code)


def output_dir() -> Path:
    try:
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # outside @hydra.main (Compose API in tests)
        from dpnlab.tracking import runs_root
        return runs_root() / "jobs" / time.strftime("%Y%m%d-%H%M%S")


def hydra_tags() -> dict[str, str]:
    try:
        hc = HydraConfig.get()
    except ValueError:
        return {"overrides": ""}
    tags = {"overrides": " ".join(hc.overrides.task)}
    if str(hc.mode) == "RunMode.MULTIRUN":
        tags["sweep_id"] = Path(hc.sweep.dir).name
        tags["sweep_dir"] = str(Path(hc.sweep.dir).resolve())
        tags["job_num"] = str(hc.job.num)
    return tags


def explicit_overrides() -> list[str]:
    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:
        return []
