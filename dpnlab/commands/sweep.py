"""``dpnlab sweep``: Hydra's multirun of :func:`dpnlab.commands.train.train_entry`, and its table.

The Hydra callback :class:`SweepSummary` (named in ``conf/config.yaml``) makes the sweep one
unit in MLflow: a parent run created before the first job (its overrides as params), whose id
every job's run carries as ``mlflow.parentRunId`` (read from ``<sweep dir>/parent.json`` by
:func:`dpnlab.jobs.job_info.hydra_tags`, so jobs in other processes find it). At the end it
prints the table of job statuses, whatever the launcher, and ends the parent with that table.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from dpnlab import console
from dpnlab.environ import set_environ
from dpnlab.rundir import HYDRA, JOB, PARENT, SEED_DIRS, SUMMARY
from dpnlab.store.lookup import read_parent
from dpnlab.store.tracking import Tracker, git_commit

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
        start_parent(config, SweepSummary.sweep_dir)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        report_sweep(Path(config.hydra.sweep.dir))


def report_sweep(sweep_dir: Path, interrupted: bool = False) -> list[dict]:
    """Print the sweep table from the job dirs; mark killed jobs' runs; count the failures.
    ``interrupted``: the sweep itself was stopped (its parent run ends KILLED)."""
    rows = []
    for job_dir in sorted((d for d in sweep_dir.glob("*") if (d / HYDRA).is_dir()),
                          key=lambda d: (len(d.name), d.name)):
        summary, started = job_dir / SUMMARY, job_dir / JOB
        try:
            row = json.loads(summary.read_text()) if summary.is_file() else {"status": "killed"}
        except (OSError, json.JSONDecodeError):
            row = {"status": "unreadable"}
        if row["status"] == "killed":   # a single run's job.json, or each seed's of a group
            for job in [started, *sorted(job_dir.glob(f"{SEED_DIRS}/{JOB}"))]:
                if job.is_file():
                    _mark_killed(json.loads(job.read_text()))
        job_cfg = _job_config(job_dir)
        if "algo" not in row and job_cfg is not None:
            row |= {k: _select(job_cfg, key) for k, key in (("algo", "algo.name"), ("eta", "eta"), ("seed", "seed"))}
        seeds = _select(job_cfg, "seeds") if job_cfg is not None else None
        if seeds:   # a group job: its seeds, as a finished group's summary names them (not `seed`'s 0)
            row["seed"] = ",".join(map(str, seeds))
        rows.append({"job": job_dir.name.split("-")[0], **row})
    console.print_sweep_summary(rows)
    SweepSummary.failed = sum(r.get("status") != "finished" for r in rows)
    finish_parent(sweep_dir, rows, interrupted)
    console.console.print(f"sweep dir: {sweep_dir}")
    return rows


def _job_config(job_dir: Path) -> DictConfig | None:
    """The job's composed config (``.hydra/config.yaml``), or None when it cannot be read."""
    try:
        return OmegaConf.load(job_dir / HYDRA / "config.yaml")
    except Exception:
        return None


def _select(config: DictConfig, key: str) -> Any:
    """A key of the sweep's base config, or None where it does not resolve (a swept key)."""
    try:
        return OmegaConf.select(config, key)
    except Exception:
        return None


def start_parent(config: DictConfig, sweep_dir: Path) -> str | None:
    """Create the sweep's parent MLflow run and write ``<sweep dir>/parent.json``.

    Store and experiment are resolved as :func:`dpnlab.commands.train.train` resolves them
    (``tracking.uri`` or the default sqlite store under ``<cwd>/runs``; ``tracking.experiment``
    or the task's), from the base config, so the parent sits beside its children. A store
    that cannot be reached here costs the nesting, not the sweep: a warning, and no parent.
    """
    overrides = [str(o) for o in (_select(config, "hydra.overrides.task") or [])]
    sweep_id = sweep_dir.name
    experiment = _select(config, "tracking.experiment") or _select(config, "task.experiment") or "Default"
    try:
        with _quick_http():
            tracker = Tracker(_select(config, "tracking.uri"), str(experiment), _select(config, "tracking.artifacts"))
            # MLflow param keys allow [\w-./ ]: `+key`/`~key` overrides become `_key`
            params = {re.sub(r"[^\w\-./ ]", "_", o.split("=", 1)[0]): o.split("=", 1)[1] if "=" in o else ""
                      for o in overrides}
            tags = {"sweep_id": sweep_id, "sweep_dir": str(sweep_dir.resolve()), "dpnlab.kind": "sweep",
                    "overrides": " ".join(overrides), "status": "running", "git_commit": git_commit(),
                    "launcher": str(_select(config, "hydra.launcher._target_") or "")}
            run_id = tracker.start(f"sweep-{sweep_id}", params, tags)
    except Exception as err:
        log.warning("sweep parent run not created (the jobs' runs will not be nested): %s", err)
        return None
    sweep_dir.mkdir(parents=True, exist_ok=True)
    (sweep_dir / PARENT).write_text(json.dumps({"run_id": run_id, "tracking_uri": tracker.uri,
                                                "experiment": tracker.experiment_name}))
    return run_id


def finish_parent(sweep_dir: Path, rows: list[dict], interrupted: bool = False) -> None:
    """End the sweep's parent run with its job table (artifacts ``sweep_table.json``/``.md``,
    counts as metrics): FINISHED when every job finished, KILLED when the sweep was stopped,
    else FAILED."""
    parent = read_parent(sweep_dir)
    if parent is None:
        return
    counts: dict[str, float] = {"jobs": float(len(rows))}
    for status in ("finished", "failed", "diverged", "invalid", "killed", "unreadable"):
        counts[f"jobs_{status}"] = float(sum(r.get("status") == status for r in rows))
    ok = all(r.get("status") == "finished" for r in rows) and len(rows) > 0
    # a single run writes <job>/job.json, a seed group <job>/seed<s>/job.json
    made_runs = any((d / JOB).is_file() or any(d.glob(f"{SEED_DIRS}/{JOB}")) for d in sweep_dir.glob("*"))
    try:
        t = Tracker(parent["tracking_uri"], parent.get("experiment", "unused"))
        t.run_id = parent["run_id"]
        if not made_runs:   # every job was bad input: like a bad `train`, leave no MLflow run behind
            _discard(t)
            (sweep_dir / PARENT).unlink(missing_ok=True)
            return
        (sweep_dir / "sweep_table.json").write_text(json.dumps(rows, indent=1, default=str))
        (sweep_dir / "sweep_table.md").write_text(_markdown(rows))
        t.log_metrics(counts, step=0)
        for name in ("sweep_table.json", "sweep_table.md"):
            t.log_artifact(sweep_dir / name)
        status = "killed" if interrupted else "finished" if ok else "failed"
        t.set_tags({"status": status})
        t.finish(status.upper())
    except Exception as err:  # the table on screen matters more than the parent's end
        log.warning("could not end the sweep's parent run %s: %s", parent.get("run_id"), err)


def _quick_http() -> contextlib.AbstractContextManager[None]:
    """Fail fast on an unreachable tracking server (MLflow retries for minutes by default):
    the parent run is a convenience, and the jobs report an unreachable store themselves.
    A value the user set is kept."""
    keys = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "1", "MLFLOW_HTTP_REQUEST_TIMEOUT": "20"}
    return set_environ({k: v for k, v in keys.items() if k not in os.environ})


def _discard(tracker) -> None:
    """Delete the parent run for good where the store can (``mlflow gc``'s own call), else
    mark it deleted."""
    store = getattr(getattr(tracker.client, "_tracking_client", None), "store", None)
    if callable(getattr(store, "_hard_delete_run", None)):
        store._hard_delete_run(tracker.run_id)
    else:
        tracker.client.delete_run(tracker.run_id)


def _markdown(rows: list[dict]) -> str:
    """The job table as a markdown table (every key any row has, in first-seen order)."""
    cols = list(dict.fromkeys(k for r in rows for k in r))
    cell = lambda v: str(v).replace("|", "\\|").replace("\n", " ")
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _mark_killed(job: dict) -> None:
    try:
        t = Tracker(job["tracking_uri"], "unused")
        t.run_id = job["run_id"]
        if t.client.get_run(t.run_id).info.status == "RUNNING":
            t.set_tags({"status": "killed"})
            t.finish("KILLED")
    except Exception as err:  # the table matters more than the mark
        log.warning("could not mark run %s killed: %s", job.get("run_id"), err)
