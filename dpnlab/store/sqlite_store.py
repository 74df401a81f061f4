"""The sqlite file behind a ``sqlite:///`` store: where it is, which state it is in, the lock
that serialises its creation, and the cached schema template that makes a fresh one in 0.1 s.

Why apart from :mod:`dpnlab.store.tracking`: these are facts about one sqlite file and the
user's cache, read and written with :mod:`sqlite3` and file locks, not MLflow calls of a run;
the tracker opens the store through them (:func:`dpnlab.store.tracking.open_store`) and reads
as one run per job. ``dpnlab import``, ``report``, ``ui`` and the preflight find the file of a
URI here too.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import sqlite3
import tempfile
from collections.abc import Iterator
from pathlib import Path

import mlflow
from mlflow.tracking import MlflowClient

from dpnlab.errors import ConfigError
from dpnlab.rundir import atomic_path, file_lock

log = logging.getLogger(__name__)

LOCK_SECONDS = 300.0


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


def store_state(db: Path) -> str:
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


def drop_template() -> None:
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


def start_from_template(db: Path) -> bool:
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
