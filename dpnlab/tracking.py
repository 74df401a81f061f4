"""MLflow tracking: one run per job, params once, metrics batched per iteration.

We talk to MLflow through :class:`mlflow.tracking.MlflowClient` (no global active-run state,
so several runs in one process — tests, the basic launcher — cannot leak into each other).
The default store is embedded sqlite under ``<cwd>/runs/`` with an *absolute* URI: MLflow 3
would otherwise pick ``./mlruns`` depending on the working directory.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import shutil
import sqlite3
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import mlflow
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from dpnlab.stops import STORE, in_store_call, store_call  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)
T = TypeVar("T")

RETRY_SECONDS = 120.0
LOCK_SECONDS = 300.0
RETRIES = {"count": 0}   # "database is locked" retries in this process (tests and diagnostics read it)

def runs_root() -> Path:
    """``<cwd>/runs`` as an absolute path: the default home of the store, artifacts and demos."""
    return (Path.cwd() / "runs").resolve()


def default_uri() -> str:
    return f"sqlite:///{runs_root() / 'mlflow.db'}"


def _retry(fn: Callable[[], T], what: str) -> T:
    """Retry on sqlite's "database is locked" with jittered exponential backoff.

    Parallel jobs (joblib, submitit on one node) share one sqlite file; sqlite serialises
    writers and MLflow surfaces a busy writer as an error instead of waiting.
    """
    delay, deadline = 0.05, time.monotonic() + RETRY_SECONDS
    with store_call():
        while True:
            try:
                return fn()
            except Exception as err:  # MlflowException / sqlalchemy OperationalError
                text = str(err).lower()
                stop_by = STORE["stop_by"]      # a stop under way: ending the runs may not take long
                if ("locked" not in text and "busy" not in text) or \
                        time.monotonic() > (deadline if stop_by is None else min(deadline, stop_by)):
                    raise
                RETRIES["count"] += 1
                log.debug("%s: database busy, retrying in %.2fs", what, delay)
                time.sleep(delay * (1 + random.random()))
                delay = min(delay * 2, 2.0)


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI (None for servers and in-memory stores)."""
    if not uri.startswith("sqlite:///"):
        return None
    path = uri.removeprefix("sqlite:///").split("?", 1)[0]
    return None if path in ("", ":memory:") else Path(path)


@contextlib.contextmanager
def store_lock(db: Path) -> Iterator[None]:
    """An exclusive lock on ``<db>.lock`` (``flock``): serialises the first-time creation of
    the sqlite store between processes. MLflow creates the tables and runs its alembic
    migrations when the first client touches a fresh file; two processes doing that at once
    fail ("duplicate column name", "table already exists") — the race of a fresh
    ``dpnlab sweep hydra/launcher=joblib``. Once the schema exists the lock is held only
    for the cheap "all tables exist" check. No-op where ``fcntl`` is missing (Windows)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover
        yield
        return
    fd = os.open(f"{db}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + LOCK_SECONDS
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{db}.lock held for over {LOCK_SECONDS:.0f}s") from None
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)  # releases the lock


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
    """A client of ``uri``. A sqlite store is created (schema, migrations) under
    :func:`store_lock`: every dpnlab process that may create the store (training, ``dpnlab ui``)
    takes the same lock, so two never migrate one fresh file at once. A fresh file starts as a
    copy of :func:`schema_template` (MLflow then adds its Default experiment as it always does)."""
    db = sqlite_path(uri)
    if db is None:
        return MlflowClient(tracking_uri=uri)
    db.parent.mkdir(parents=True, exist_ok=True)
    with store_call(), store_lock(db):   # MlflowClient builds the store (schema, migrations) here
        if not db.exists() or db.stat().st_size == 0:
            _start_from_template(db)
        return _retry(lambda: MlflowClient(tracking_uri=uri), "open store")


# ------------------------------------------------------------------ a fresh store in 0.1 s
# MLflow creates a sqlite store by running its ~60 alembic migrations one by one: 5-12 s on a
# 2-core CPU, for every new working directory (every test, every fresh clone's first run). The
# schema depends only on the MLflow version, so it is built once per version, kept in the user's
# cache and copied. Where the cache cannot be used (unwritable, DPNLAB_CACHE_DIR=off) MLflow
# migrates the file itself, as before.
CACHE_ENV = "DPNLAB_CACHE_DIR"


def cache_dir() -> Path | None:
    """``$DPNLAB_CACHE_DIR``, else ``$XDG_CACHE_HOME/dpnlab`` or ``~/.cache/dpnlab``; None for ``off``."""
    chosen = os.environ.get(CACHE_ENV)
    if chosen is not None:
        return None if chosen.strip().lower() in ("", "off") else Path(chosen).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dpnlab"


def schema_template() -> Path | None:
    """An empty, fully migrated MLflow sqlite store for this MLflow version, without the Default
    experiment (whose artifact location MLflow derives from the working directory at creation).
    Built once, under its own lock, and written by rename: a template is never half-written."""
    root = cache_dir()
    if root is None:
        return None
    template = root / f"mlflow-{mlflow.__version__}-schema.db"
    if _is_schema(template):
        return template
    root.mkdir(parents=True, exist_ok=True)
    with store_lock(template):
        if _is_schema(template):
            return template
        template.unlink(missing_ok=True)    # not a store (damaged by hand, a foreign file): rebuilt
        build = Path(tempfile.mkdtemp(prefix=".build-", dir=root))
        try:
            MlflowClient(tracking_uri=f"sqlite:///{build / 'store.db'}")   # the migrations, once
            src, dst = sqlite3.connect(build / "store.db"), sqlite3.connect(build / "schema.db")
            try:
                src.backup(dst)      # a consistent copy, whatever MLflow's engine still holds open
                with dst:
                    dst.execute("DELETE FROM experiments WHERE experiment_id = 0")
            finally:
                src.close()
                dst.close()
            os.replace(build / "schema.db", template)
        finally:
            shutil.rmtree(build, ignore_errors=True)
    return template


def _is_schema(path: Path) -> bool:
    """``path`` is an intact sqlite file with MLflow's tables and a migration head."""
    if not path.is_file():
        return False
    try:
        con = sqlite3.connect(path)
        try:
            return con.execute("pragma quick_check").fetchone() == ("ok",) and \
                len(con.execute("select version_num from alembic_version").fetchall()) == 1 and \
                con.execute("select count(*) from experiments").fetchone() == (0,)
        finally:
            con.close()
    except sqlite3.Error:
        return False


def _start_from_template(db: Path) -> bool:
    """Put a copy of the schema template at ``db`` (by rename: a store is never half-copied);
    True if it did. Any failure leaves ``db`` as it was, for MLflow to create the usual way."""
    part = db.with_name(f".{db.name}.{os.getpid()}.part")
    try:
        template = schema_template()
        if template is None:
            return False
        shutil.copyfile(template, part)
        os.replace(part, db)
        return True
    except Exception as err:   # the cache is a shortcut, never a reason to fail
        log.debug("store template not used (%s): MLflow creates %s", err, db)
        return False
    finally:
        part.unlink(missing_ok=True)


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
            return _retry(get_or_create, "experiment")
        with store_lock(self._db):       # no create/create race between parallel jobs
            return _retry(get_or_create, "experiment")

    def start(self, run_name: str, params: dict[str, str], tags: dict[str, str]) -> str:
        from mlflow.entities import Param
        with store_call():   # one call: a stop during it arrives once run_id is known (the guard ends that run)
            exp_id = self.experiment_id()
            run = _retry(lambda: self.client.create_run(exp_id, run_name=run_name, tags=tags), "create_run")
            self.run_id = run.info.run_id
            items = [Param(k, v[:6000]) for k, v in params.items()]
            for i in range(0, len(items), 100):
                _retry(lambda chunk=items[i:i + 100]: self.client.log_batch(self.run_id, params=chunk), "params")
        return self.run_id

    def attach(self, run_id: str) -> None:
        """Continue an existing run (resume): params are immutable and are not logged again."""
        self.run_id = run_id
        _retry(lambda: self.client.update_run(run_id, status="RUNNING"), "update_run")

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """All of an iteration's metrics in one request."""
        ts = int(time.time() * 1000)
        batch = [Metric(k, float(v), ts, step) for k, v in metrics.items()]
        _retry(lambda: self.client.log_batch(self.run_id, metrics=batch), "metrics")

    def log_missing(self, history: list[dict]) -> int:
        """Log the checkpointed iterations whose metrics the store lacks (resume after a kill
        between the checkpoint and the metric write): no step missing, none duplicated."""
        have = {m.step for m in _retry(lambda: self.client.get_metric_history(self.run_id, "train/avg_reward"),
                                       "history")}
        missing = [h for h in history if h["step"] not in have]
        for h in missing:
            self.log_metrics({k: v for k, v in h.items() if k != "step"}, step=h["step"])
        return len(missing)

    def set_tags(self, tags: dict[str, str]) -> None:
        from mlflow.entities import RunTag
        _retry(lambda: self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()]), "tags")

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        if Path(path).is_dir():
            _retry(lambda: self.client.log_artifacts(self.run_id, str(path), artifact_path), "artifacts")
        else:
            _retry(lambda: self.client.log_artifact(self.run_id, str(path), artifact_path), "artifact")

    def artifact_uri(self) -> str:
        return _retry(lambda: self.client.get_run(self.run_id).info.artifact_uri, "get_run")

    def status(self) -> str:
        return _retry(lambda: self.client.get_run(self.run_id).info.status, "get_run")

    def finish(self, status: str = "FINISHED") -> None:
        if self.run_id is not None:
            _retry(lambda: self.client.set_terminated(self.run_id, status=status), "terminate")
