"""MLflow tracking: one run per job, params once, metrics batched per iteration.

We talk to MLflow through :class:`mlflow.tracking.MlflowClient` (no global active-run state,
so several runs in one process — tests, the basic launcher — cannot leak into each other).
The default store is embedded sqlite under ``<cwd>/runs/`` with an *absolute* URI: MLflow 3
would otherwise pick ``./mlruns`` depending on the working directory. The sqlite file itself (its
state, its creation lock, the schema template a fresh one is copied from) is
:mod:`dpnlab.store.sqlite_store`.
"""

from __future__ import annotations

import logging
import random
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from dpnlab.errors import ConfigError, NoSpace, no_space_left
from dpnlab.store.held_stops import STORE, store_call
from dpnlab.store.sqlite_store import drop_template, sqlite_path, start_from_template, store_lock, store_state

log = logging.getLogger(__name__)
T = TypeVar("T")

RETRY_SECONDS = 120.0
RETRIES = {"count": 0}   # "database is locked" retries in this process (tests and diagnostics read it)


def runs_root() -> Path:
    """``<cwd>/runs`` as an absolute path: the default home of the store, artifacts and demos."""
    return (Path.cwd() / "runs").resolve()


def default_uri() -> str:
    return f"sqlite:///{runs_root() / 'mlflow.db'}"


def _retry(fn: Callable[[], T], what: str, where: Path | None = None) -> T:
    """Retry on sqlite's "database is locked" with jittered exponential backoff.

    Parallel jobs (joblib, submitit on one node) share one sqlite file; sqlite serialises
    writers and MLflow surfaces a busy writer as an error instead of waiting. A full disk
    ("database or disk is full", ENOSPC while copying an artifact) is :class:`NoSpace`
    naming the file (``where``: the store, when the error names none).
    """
    delay, deadline = 0.05, time.monotonic() + RETRY_SECONDS
    with store_call():
        while True:
            try:
                return fn()
            except Exception as err:  # MlflowException / sqlalchemy OperationalError
                text = str(err).lower()
                stop_by = STORE["stop_by"]      # a stop under way: ending the runs may not take long
                if no_space_left(err) and not isinstance(err, NoSpace):
                    raise NoSpace(getattr(err, "filename", None) or where or "the store") from err
                if ("locked" not in text and "busy" not in text) or \
                        time.monotonic() > (deadline if stop_by is None else min(deadline, stop_by)):
                    raise
                RETRIES["count"] += 1
                log.debug("%s: database busy, retrying in %.2fs", what, delay)
                time.sleep(delay * (1 + random.random()))
                delay = min(delay * 2, 2.0)


def git_commit(cwd: Path | None = None) -> str:
    """HEAD of the git checkout holding the dpnlab source (not of the working directory, which
    may be any folder or another repository); "unknown" for an installed wheel."""
    cwd = cwd or Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def resolve_uri(uri: str | None) -> str:
    """The store URI as an absolute one: the default store, and a relative sqlite path, are
    made absolute against the working directory now, so that a checkpoint that records it
    resumes into the same store from any directory."""
    if not uri:
        return default_uri()
    db = sqlite_path(uri)
    if db is not None and not db.is_absolute():
        query = uri.partition("?")[1] + uri.partition("?")[2]
        return f"sqlite:///{db.resolve()}{query}"
    return uri


def open_store(uri: str) -> MlflowClient:
    """A client of ``uri``, or one :class:`ConfigError` line naming the store.

    An existing sqlite store (MLflow's tables in it) is opened without any lock: reading needs
    none, so a read-only store opens (``dpnlab report``/``claims``). A store still to be made
    is created (schema, migrations) under :func:`store_lock`: every dpnlab process that may
    create the store (training, ``dpnlab ui``) takes the same lock, so two never migrate one
    fresh file at once. A fresh file starts as a copy of
    :func:`~dpnlab.store.sqlite_store.schema_template` (MLflow then adds its Default experiment
    as it always does); a copy MLflow cannot open is removed with the template, and MLflow
    creates the store itself."""
    db = sqlite_path(uri)
    if db is None:
        return MlflowClient(tracking_uri=uri)
    if store_state(db) == "store":
        return _client(uri)
    db.parent.mkdir(parents=True, exist_ok=True)
    with store_call(), store_lock(db):   # MlflowClient builds the store (schema, migrations) here
        copied = False
        if store_state(db) == "fresh":
            copied = start_from_template(db)
        try:
            return _client(uri)
        except ConfigError:
            if not copied:
                raise
        log.warning("the store template made a store MLflow cannot open: it is removed, MLflow creates %s", db)
        _forget_engine(uri)
        db.unlink(missing_ok=True)
        drop_template()
        return _client(uri)


def _client(uri: str) -> MlflowClient:
    try:
        return _retry(lambda: MlflowClient(tracking_uri=uri), "open store")
    except Exception as err:   # a DatabaseError, an out-of-date schema, a store MLflow cannot migrate
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ConfigError(f"tracking.uri: cannot open the store {uri} ({type(err).__name__}: {first})") from None


def _forget_engine(uri: str) -> None:
    """Close MLflow's cached engine of ``uri`` (it keeps one per URI for the process): the next
    client then opens the file at that path anew, not the one just removed."""
    try:
        from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore
        engine = SqlAlchemyStore._engine_map.pop(uri, None)
        if engine is not None:
            engine.dispose()
    except Exception as err:  # pragma: no cover  (an MLflow without the cache)
        log.debug("engine of %s not closed: %s", uri, err)



class Tracker:
    """One MLflow run. Create it only after the config, env and demos are known good."""

    def __init__(self, uri: str | None, experiment: str, artifacts: str | None = None):
        self.uri = resolve_uri(uri)
        self.experiment_name = experiment
        self._db = sqlite_path(self.uri)
        self.client = open_store(self.uri)
        self.run_id: str | None = None
        self._artifact_location = None
        if self.uri.startswith("sqlite:"):
            self._artifact_location = (Path(artifacts).resolve() if artifacts else runs_root() / "artifacts").as_uri()

    def _call(self, fn: Callable[[], T], what: str) -> T:
        """A store call (:func:`_retry`); a full disk under the store or the artifacts is :class:`NoSpace`."""
        return _retry(fn, what, where=self._db)

    def experiment_id(self) -> str:
        def get_or_create() -> str:
            exp = self.client.get_experiment_by_name(self.experiment_name)
            if exp is not None:
                return exp.experiment_id
            try:
                return self.client.create_experiment(self.experiment_name, artifact_location=self._artifact_location)
            except Exception:  # created meanwhile by a parallel job
                exp = self.client.get_experiment_by_name(self.experiment_name)
                if exp is None:
                    raise
                return exp.experiment_id
        if self._db is None:
            return self._call(get_or_create, "experiment")
        with store_lock(self._db):       # no create/create race between parallel jobs
            return self._call(get_or_create, "experiment")

    def start(self, run_name: str, params: dict[str, str], tags: dict[str, str]) -> str:
        with store_call():   # one call: a stop during it arrives once run_id is known (the guard ends that run)
            exp_id = self.experiment_id()
            run = self._call(lambda: self.client.create_run(exp_id, run_name=run_name, tags=tags), "create_run")
            self.run_id = run.info.run_id
            self.log_params(params)
        return self.run_id

    def log_params(self, params: dict[str, str], only_missing: bool = False) -> None:
        """The run's params, 100 a request; ``only_missing``: those the run lacks (a run whose
        start a kill cut short is started again: MLflow refuses a param changed)."""
        from mlflow.entities import Param
        if only_missing:
            have = self._call(lambda: self.client.get_run(self.run_id).data.params, "get_run")
            params = {k: v for k, v in params.items() if k not in have}
        items = [Param(k, v[:6000]) for k, v in params.items()]
        for i in range(0, len(items), 100):
            self._call(lambda chunk=items[i:i + 100]: self.client.log_batch(self.run_id, params=chunk), "params")

    def attach(self, run_id: str) -> None:
        """Continue an existing run (resume): params are immutable and are not logged again."""
        self.run_id = run_id
        self._call(lambda: self.client.update_run(run_id, status="RUNNING"), "update_run")

    def log_metrics(self, metrics: dict[str, float], step: int,
                    series: list[tuple[int, dict[str, float]]] = ()) -> None:
        """All of an iteration's metrics in one request, with ``series`` (its per-target-update
        diagnostics: (step, metrics) each) in the same one: a kill leaves all of them or none."""
        ts = int(time.time() * 1000)
        batch = [Metric(k, float(v), ts, step) for k, v in metrics.items()]
        batch += [Metric(k, float(v), ts, int(s)) for s, values in series for k, v in values.items()]
        for i in range(0, len(batch), 1000):   # MLflow's limit per request (an iteration holds far fewer)
            chunk = batch[i:i + 1000]
            self._call(lambda chunk=chunk: self.client.log_batch(self.run_id, metrics=chunk), "metrics")

    def log_missing(self, history: list[dict]) -> int:
        """Log the checkpointed iterations whose metrics the store lacks (resume after a kill
        between the checkpoint and the metric write): no step missing, none duplicated."""
        have = {m.step for m in self._call(lambda: self.client.get_metric_history(self.run_id, "train/avg_reward"),
                                       "history")}
        missing = [h for h in history if h["step"] not in have]
        for h in missing:
            self.log_metrics({k: v for k, v in h.items() if k not in ("step", "updates")}, step=h["step"],
                             series=h.get("updates", ()))
        return len(missing)

    def set_tags(self, tags: dict[str, str]) -> None:
        from mlflow.entities import RunTag
        batch = [RunTag(k, str(v)) for k, v in tags.items()]
        self._call(lambda: self.client.log_batch(self.run_id, tags=batch), "tags")

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        if Path(path).is_dir():
            self._call(lambda: self.client.log_artifacts(self.run_id, str(path), artifact_path), "artifacts")
        else:
            self._call(lambda: self.client.log_artifact(self.run_id, str(path), artifact_path), "artifact")

    def artifact_uri(self) -> str:
        return self._call(lambda: self.client.get_run(self.run_id).info.artifact_uri, "get_run")

    def status(self) -> str:
        return self._call(lambda: self.client.get_run(self.run_id).info.status, "get_run")

    def finish(self, status: str = "FINISHED") -> None:
        if self.run_id is not None:
            self._call(lambda: self.client.set_terminated(self.run_id, status=status), "terminate")
