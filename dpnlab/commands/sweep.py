"""``dpnlab sweep``: Hydra's multirun of :func:`dpnlab.commands.train.train_entry`, and its table.

The Hydra callback :class:`SweepSummary` (named in ``conf/config.yaml``) prints the table of
job statuses at the end of a multirun, whatever the launcher.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from dpnlab.commands.common import JOB, SUMMARY

log = logging.getLogger("dpnlab")


class SweepSummary(Callback):
    """Hydra callback: at the end of a multirun, a table of the jobs' statuses and results.

    Each job writes ``job.json`` (its MLflow run id) when it starts and ``summary.json`` when it
    ends, whatever launcher ran it (basic, joblib, submitit), so the table is read from disk,
    not from the launcher's return values. A job with the first and not the second was killed:
    its MLflow run is marked KILLED instead of staying RUNNING forever.
    """

    failed = 0
    sweep_dir: Path | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        SweepSummary.sweep_dir = Path(config.hydra.sweep.dir)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        report_sweep(Path(config.hydra.sweep.dir))


def report_sweep(sweep_dir: Path) -> list[dict]:
    """Print the sweep table from the job dirs; mark killed jobs' runs; count the failures."""
    from dpnlab import console
    rows = []
    for job_dir in sorted((d for d in sweep_dir.glob("*") if (d / ".hydra").is_dir()),
                          key=lambda d: (len(d.name), d.name)):
        summary, started = job_dir / SUMMARY, job_dir / JOB
        try:
            row = json.loads(summary.read_text()) if summary.is_file() else {"status": "killed"}
        except (OSError, json.JSONDecodeError):
            row = {"status": "unreadable"}
        if row["status"] == "killed" and started.is_file():
            _mark_killed(json.loads(started.read_text()))
        if "algo" not in row:
            job_cfg = OmegaConf.load(job_dir / ".hydra" / "config.yaml")
            row |= {"algo": job_cfg.algo.name, "eta": job_cfg.eta, "seed": job_cfg.seed}
        rows.append({"job": job_dir.name.split("-")[0], **row})
    console.print_sweep_summary(rows)
    SweepSummary.failed = sum(r.get("status") != "finished" for r in rows)
    console.console.print(f"sweep dir: {sweep_dir}")
    return rows


def _mark_killed(job: dict) -> None:
    from dpnlab.tracking import Tracker
    try:
        t = Tracker(job["tracking_uri"], "unused")
        t.run_id = job["run_id"]
        if t.client.get_run(t.run_id).info.status == "RUNNING":
            t.set_tags({"status": "killed"})
            t.finish("KILLED")
    except Exception as err:  # the table matters more than the mark
        log.warning("could not mark run %s killed: %s", job.get("run_id"), err)
