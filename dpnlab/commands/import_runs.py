"""``dpnlab import DIR... [tracking.uri=URI]``: the runs a report archived (``runs.csv``,
``metrics.csv.gz``: :mod:`dpnlab.store.archive`) loaded into a store, so that ``dpnlab report``,
``dpnlab claims`` and the MLflow UI work again on a machine that never trained them (a fresh
clone, a colleague's laptop). Importing is idempotent and order-independent: each run is kept
once, as its best copy (identity and order: :mod:`dpnlab.store.archive`). Bad input (a damaged
archive, a store that is no MLflow store): one line, exit 2, and the store left as it was.
"""

from __future__ import annotations

import sqlite3
import sys
from pathlib import Path

from dpnlab import console
from dpnlab.errors import ConfigError
from dpnlab.store import archive
from dpnlab.store.sqlite_store import sqlite_path, sqlite_tables
from dpnlab.store.tracking import resolve_uri

USAGE = "dpnlab import DIR [DIR ...] [tracking.uri=URI]   (folders written by dpnlab report)"


def parse_args(argv: list[str]) -> tuple[str | None, list[Path]]:
    """(store URI or None for the default, archive folders); a ConfigError for bad input."""
    uri, folders = None, []
    for arg in argv:
        if "=" in arg:
            key, _, value = arg.partition("=")
            if key != "tracking.uri":
                raise ConfigError(f"import: unknown key {key!r} (only tracking.uri=...)")
            if not value:
                raise ConfigError("tracking.uri: empty")
            uri = value
        else:
            folders.append(Path(arg))
    if not folders:
        raise ConfigError(f"import: no folder given (usage: {USAGE})")
    for folder in folders:
        if not folder.is_dir():
            raise ConfigError(f"import: no folder {folder}")
    check_store(resolve_uri(uri))
    return uri, folders


def check_store(uri: str) -> None:
    """A sqlite store that exists must be an MLflow store: MLflow would otherwise add its tables
    to someone else's database, or fail with a traceback on a damaged file (read-only check)."""
    db = sqlite_path(uri)
    if db is None:
        return
    if db.parent.exists() and not db.parent.is_dir():
        raise ConfigError(f"tracking.uri: {db.parent} is not a folder")
    if db.is_dir():
        raise ConfigError(f"tracking.uri: {db} is a folder, not a sqlite file")
    if not db.is_file() or db.stat().st_size == 0:
        return
    try:
        tables = sqlite_tables(db)
    except sqlite3.Error as err:
        raise ConfigError(f"tracking.uri: {db} is not a sqlite database ({err})") from None
    if not {"runs", "alembic_version"} <= tables:
        raise ConfigError(f"tracking.uri: {db} is a sqlite database but not an MLflow store (no runs table)")


def main(argv: list[str]) -> int:
    try:
        uri, folders = parse_args(argv)
        done = archive.import_dirs(uri, folders)     # reads and checks every folder first
    except ConfigError as err:
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    columns = ["folder", "imported", "replaced", "not imported"]   # not imported: as good a copy is there
    rows = [dict(zip(columns, (str(f), n, r, k))) for f, n, r, k in done]
    console.console.print(console.table(f"import into {resolve_uri(uri)}", rows, columns))
    return 0
