"""``dpnlab import DIR... [tracking.uri=URI]``: the runs a report archived (``runs.csv``,
``metrics.csv.gz``: :mod:`dpnlab.archive`) loaded into a store, so that ``dpnlab report``,
``dpnlab claims`` and the MLflow UI work again on a machine that never trained them (a fresh
clone, a colleague's laptop). Bad input: one line, exit 2, and the store left untouched.
"""

from __future__ import annotations

import sys
from pathlib import Path

from dpnlab import archive, console
from dpnlab.config import ConfigError
from dpnlab.tracking import resolve_uri, sqlite_path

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
    db = sqlite_path(resolve_uri(uri))
    if db is not None and db.parent.exists() and not db.parent.is_dir():
        raise ConfigError(f"tracking.uri: {db.parent} is not a folder")
    return uri, folders


def main(argv: list[str]) -> int:
    try:
        uri, folders = parse_args(argv)
        done = archive.import_dirs(uri, folders)     # reads and checks every folder first
    except ConfigError as err:
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    rows = [{"folder": str(f), "imported": n, "already there": k} for f, n, k in done]
    columns = ["folder", "imported", "already there"]
    console.console.print(console.table(f"import into {resolve_uri(uri)}", rows, columns))
    return 0
