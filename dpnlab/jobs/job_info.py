"""What the commands share: the one-line error exit, a job's output dir, Hydra's run info.

Each command lives in its own module of this package; ``dpnlab.cli`` only parses and dispatches.
"""

from __future__ import annotations

import sys
from pathlib import Path

from hydra.core.hydra_config import HydraConfig

from dpnlab.rundir import stamped_dir
from dpnlab.store.lookup import read_parent
from dpnlab.store.tracking import runs_root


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
        return stamped_dir(runs_root() / "jobs")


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
        parent = read_parent(Path(hc.sweep.dir))
        if parent is not None:   # the sweep's parent run (dpnlab.commands.sweep): the UI nests the jobs under it
            tags["mlflow.parentRunId"] = parent["run_id"]
    return tags


def explicit_overrides() -> list[str]:
    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:
        return []
