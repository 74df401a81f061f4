"""MLflow tracking: one run per job, params once, metrics batched per iteration.

We talk to MLflow through :class:`mlflow.tracking.MlflowClient` (no global active-run state,
so several runs in one process — tests, the basic launcher — cannot leak into each other).
The default store is embedded sqlite under ``<cwd>/runs/`` with an *absolute* URI: MLflow 3
would otherwise pick ``./mlruns`` depending on the working directory.
"""

from __future__ import annotations

import contextlib
import functools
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

from dpnlab.errors import ConfigError, NoSpace, no_space_left
from dpnlab.rundir import atomic_path, file_lock
from dpnlab.store.held_stops import STORE, store_call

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
    for the cheap "all tables exist" check (:func:`dpnlab.rundir.file_lock`)."""
    with contextlib.ExitStack() as held:
        try:
            held.enter_context(file_lock(Path(f"{db}.lock"), wait=LOCK_SECONDS, mode=0o644))
        except TimeoutError:
            raise
        except OSError as err:   # a read-only folder: reading the store needs no lock (open_store), writing does
            raise ConfigError(f"tracking.uri: cannot write the store {db} ({err.strerror}): a read-only store "
                              "can be read, not written") from None
        yield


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
    fresh file at once. A fresh file starts as a copy of :func:`schema_template` (MLflow then
    adds its Default experiment as it always does); a copy MLflow cannot open is removed with
    the template, and MLflow creates the store itself."""
    db = sqlite_path(uri)
    if db is None:
        return MlflowClient(tracking_uri=uri)
    if _store_state(db) == "store":
        return _client(uri)
    db.parent.mkdir(parents=True, exist_ok=True)
    with store_call(), store_lock(db):   # MlflowClient builds the store (schema, migrations) here
        copied = False
        if _store_state(db) == "fresh":
            copied = _start_from_template(db)
        try:
            return _client(uri)
        except ConfigError:
            if not copied:
                raise
        log.warning("the store template made a store MLflow cannot open: it is removed, MLflow creates %s", db)
        _forget_engine(uri)
        db.unlink(missing_ok=True)
        _drop_template()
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


def _store_state(db: Path) -> str:
    """``fresh`` (no file, or an empty one), ``store`` (MLflow's tables are there) or ``partial``
    (a store MLflow began and did not finish: it completes it). Read without writing; a file
    that is not a store MLflow made is a :class:`ConfigError` (MLflow would add its tables to
    any sqlite file, and fail on anything else with a traceback)."""
    if db.is_dir():
        raise ConfigError(f"tracking.uri: {db} is a folder, not a sqlite file")
    if not db.exists() or db.stat().st_size == 0:
        return "fresh"
    try:
        tables = sqlite_tables(db)
    except sqlite3.Error as err:
        raise ConfigError(f"tracking.uri: {db} is not an MLflow store ({err})") from None
    expected = _schema()[0]
    if expected and expected <= tables and "alembic_version" in tables:
        return "store"
    if tables and "alembic_version" not in tables and not tables & (expected or {"experiments", "runs"}):
        raise ConfigError(f"tracking.uri: {db} is a sqlite file without MLflow's tables (not an MLflow store)")
    return "partial"


def sqlite_tables(db: Path) -> set[str]:
    """The tables of the sqlite file ``db``, read without writing (``sqlite3.Error`` for a file
    that is not a sqlite database)."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return {name for (name,) in con.execute("select name from sqlite_master where type = 'table'")}
    finally:
        con.close()


@functools.cache
def _schema() -> tuple[frozenset[str], str | None]:
    """This MLflow's tables (its ORM's: MLflow's own check of a store) and its migration head."""
    try:
        from mlflow.store.db.utils import Base, _get_latest_schema_revision  # imports every ORM module
        return frozenset(Base.metadata.tables), _get_latest_schema_revision()
    except Exception:  # pragma: no cover  (an MLflow without them: MLflow's own checks decide)
        return frozenset(), None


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
    """``path`` is an intact sqlite file with this MLflow's tables at its migration head and no
    experiment: a file that merely looks like one (an ``alembic_version`` row, an empty
    ``experiments`` table) would be copied into every new store."""
    if not path.is_file():
        return False
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            if con.execute("pragma quick_check").fetchone() != ("ok",):
                return False
            heads = [v for (v,) in con.execute("select version_num from alembic_version")]
            tables = {name for (name,) in con.execute("select name from sqlite_master where type = 'table'")}
            empty = con.execute("select count(*) from experiments").fetchone() == (0,)
        finally:
            con.close()
    except sqlite3.Error:
        return False
    expected, head = _schema()
    return len(heads) == 1 and (head is None or heads[0] == head) and expected <= tables and empty


def _drop_template() -> None:
    """Remove the template (it made a store MLflow could not open): the next fresh store rebuilds it."""
    root = cache_dir()
    if root is None:
        return
    template = root / f"mlflow-{mlflow.__version__}-schema.db"
    try:
        with store_lock(template):
            template.unlink(missing_ok=True)
    except (OSError, ConfigError) as err:
        log.debug("store template %s not removed: %s", template, err)


def _start_from_template(db: Path) -> bool:
    """Put a copy of the schema template at ``db`` (by rename: a store is never half-copied);
    True if it did. Any failure leaves ``db`` as it was, for MLflow to create the usual way."""
    try:
        template = schema_template()
        if template is None:
            return False
        with atomic_path(db, suffix=".part") as part:
            shutil.copyfile(template, part)
        return True
    except Exception as err:   # the cache is a shortcut, never a reason to fail
        log.debug("store template not used (%s): MLflow creates %s", err, db)
        return False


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
