"""A run, found from what a user names it by: an MLflow run id, its run dir or its checkpoint
file; its checkpoint, and the config it was trained with.

``resume=`` (:mod:`dpnlab.jobs.resume`) and ``dpnlab rollout``/``gradcam``
(:mod:`dpnlab.commands.rollout`) both look runs up here, so the lookup and the config rebuilt from the
checkpoint are one code path. Messages name the key ``resume`` (the rollout commands rename it).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from mlflow.tracking import MlflowClient

from dpnlab.config import Config, validate
from dpnlab.errors import ConfigError
from dpnlab.rundir import CHECKPOINT, JOB, PARENT
from dpnlab.seed_run import read_checkpoint
from dpnlab.store.sqlite_store import sqlite_path
from dpnlab.store.tracking import default_uri, open_store


def read_parent(sweep_dir: Path) -> dict | None:
    """The sweep's parent run, from ``<sweep dir>/parent.json``: a file, so that jobs in other
    processes (joblib, submitit) find it too. None when the sweep has none (it could not be
    created) or the file is unreadable: the jobs then run unnested rather than fail."""
    try:
        parent = json.loads((Path(sweep_dir) / PARENT).read_text())
    except (OSError, ValueError):
        return None
    return parent if isinstance(parent, dict) and parent.get("run_id") else None


def locate(target: str, uri: str | None) -> Path:
    """``target`` as a path: itself (a run dir or a checkpoint file), or for an MLflow run id
    (32 hex digits, no such file) the run's ``out_dir`` tag in the store at ``uri``."""
    path = Path(target)
    if path.exists() or not re.fullmatch(r"[0-9a-f]{32}", target):
        return path
    uri = uri or default_uri()
    if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).is_file():
        raise ConfigError(f"resume: no MLflow run {target}: there is no store at {uri}")
    try:
        tags = MlflowClient(uri).get_run(target).data.tags
    except Exception:
        raise ConfigError(f"resume: no MLflow run {target} in {uri}") from None
    if "out_dir" not in tags:
        raise ConfigError(f"resume: MLflow run {target} has no out_dir tag (not a dpnlab run)")
    return Path(tags["out_dir"])


def read_state(path: Path) -> dict:
    """The checkpoint at ``path`` (a run dir or its checkpoint file), or for a run stopped before
    its first checkpoint (its MLflow run made, or about to be) the state of its start: its config
    from ``job.json``, iteration 0, ``start: True`` (the run starts again, in the same MLflow run
    where it has one). Neither: :func:`read_checkpoint`'s error."""
    path = Path(path)
    run_dir = path if path.is_dir() else path.parent
    if not (run_dir / CHECKPOINT).is_file() and (path.is_dir() or path.name == CHECKPOINT):
        try:
            job = json.loads((run_dir / JOB).read_text())
        except (OSError, ValueError):
            job = None
        if isinstance(job, dict) and isinstance(job.get("config"), dict):
            return {"path": str(run_dir / CHECKPOINT), "config": job["config"], "run_id": job.get("run_id"),
                    "loop": {"iteration": 0}, "start": True}
    return read_checkpoint(path)


def check_store(uri: str, run_id: str | None, key: str = "resume") -> None:
    """The store ``uri`` exists and holds the run: one :class:`ConfigError` line otherwise, and
    nothing created (a client of a missing sqlite file would make a new, empty store there)."""
    db = sqlite_path(uri)
    if db is not None and not db.is_file():
        raise ConfigError(f"{key}: the run's store {uri} does not exist (moved or deleted?); "
                          + (f"MLflow run {run_id} is in it" if run_id else "the run was logged to it"))
    if run_id is None:
        return
    try:
        open_store(uri).get_run(run_id)
    except ConfigError:
        raise
    except Exception:
        raise ConfigError(f"{key}: MLflow run {run_id} is not in the store {uri} (moved or replaced?)") from None


def find_run(uri: str, out_dir: Path) -> str | None:
    """The id of the MLflow run whose ``out_dir`` tag is ``out_dir`` (a run killed before its
    ``job.json`` recorded the id), or None."""
    where = str(Path(out_dir).resolve())
    quote = "'" if "'" not in where else '"' if '"' not in where else None
    if quote is None:
        return None
    try:
        client = open_store(uri)
        ids = [e.experiment_id for e in client.search_experiments()]
        found = client.search_runs(ids, f"tags.out_dir = {quote}{where}{quote}", max_results=1) if ids else []
    except Exception:   # no store, no such run: the run starts afresh
        return None
    return found[0].info.run_id if found else None


def saved_config(state: dict) -> Config:
    """The config a checkpoint was trained with, validated as a new run's is."""
    saved = state["config"]
    task = saved["task"]
    saved["task"] = {k: task[k] for k in ("name", "env_id", "experiment")} | task.get("kwargs", {})
    try:
        return validate(saved)
    except ConfigError as err:
        raise ConfigError(f"checkpoint {state['path']}: its config is invalid here ({err})") from None


def job_uri(state: dict) -> str | None:
    """The store the run was logged to, from ``job.json`` beside its checkpoint (None if unreadable)."""
    try:
        return json.loads((Path(state["path"]).parent / JOB).read_text())["tracking_uri"]
    except (OSError, ValueError, KeyError):
        return None


def load(target: str, uri: str | None = None) -> tuple[Config, dict]:
    """The checkpoint named by ``target`` and the config it was trained with (its store URI
    filled from ``job.json`` for a checkpoint from before the URI was recorded)."""
    state = read_checkpoint(locate(target, uri))
    cfg = saved_config(state)
    if not cfg.tracking.uri:
        cfg.tracking.uri = job_uri(state) or cfg.tracking.uri
    return cfg, state
