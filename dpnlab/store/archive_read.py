"""An archive folder (``runs.csv``, ``metrics.csv.gz``: :mod:`dpnlab.store.archive`) read and
checked, each run as the :class:`Copy` that the import compares with the other copies of it.

Why apart from :mod:`dpnlab.store.archive` (writing an archive, loading it into a store):
reading needs no store, so every folder given is read and checked whole before any store is
opened (or created), and the checks are tested on files alone. The archive's format (file and
column names, the identity tag, :func:`portable` paths) is declared here; the writing uses it.

What is checked: required columns, every row complete (a row cut short, a file without its final
newline, a quote left open), a non-empty ``run_id``/``experiment``/``run_name``, a status of
MLflow's ``RunStatus``, times in integer ms, no ``run_id`` twice; metrics really gzip-compressed
CSV, integer ``step``/``timestamp``, a number as ``value`` (empty: NaN, as older archives wrote
it), every ``run_id`` one of ``runs.csv``. The first fault is one ConfigError naming the file
and its line; the store stays exactly as it was.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

from mlflow.entities import RunStatus

from dpnlab.errors import ConfigError

if TYPE_CHECKING:
    import pandas as pd

RUNS = "runs.csv"
METRICS = "metrics.csv.gz"
RUN_COLUMNS = ("run_id", "experiment", "run_name", "mlflow_status", "start_time", "end_time")
METRIC_COLUMNS = ("run_id", "key", "step", "value", "timestamp")
SOURCE_TAG = "dpnlab.source_run"
STATUSES = tuple(sorted(RunStatus.to_string(s) for s in RunStatus.all_status()))
#: which copy of a run is kept first: a finished one, then one that ended otherwise, then a snapshot
RANK = {"FINISHED": 2, "FAILED": 1, "KILLED": 1, "RUNNING": 0, "SCHEDULED": 0}
_FLOAT_MAX = 1.7976931348623157e308      # MLflow's sqlite store keeps ±inf as ±this
# an absolute path: after sqlite:/// or file://, or where a word, path or URL cannot go on
_ABS_PATH = re.compile(r"(?:(?P<scheme>sqlite:///|file://)|(?<![\w./~:>-]))(?P<path>/[^\s'\",;()\[\]{}<>]+)")


def portable(text: str) -> str:
    """``text`` with each absolute path made one of no machine: from its last ``runs`` folder
    on, else ``<abs>/<name>`` (``sqlite:////x/runs/mlflow.db`` -> ``sqlite:///runs/mlflow.db``).
    Idempotent, so an archive written before this rule reads as one written after it."""
    def relative(m: re.Match) -> str:
        parts = [p for p in m["path"].split("/") if p]
        if "runs" in parts:
            rel = "/".join(parts[len(parts) - 1 - parts[::-1].index("runs"):])
        else:
            rel = f"<abs>/{parts[-1]}" if parts else "<abs>"
        return ("sqlite:///" if m["scheme"] == "sqlite:///" else "") + rel
    return _ABS_PATH.sub(relative, text)


def _value(v: float) -> float:
    """A metric value as the sqlite store gives it back: ±inf as ±max, -0.0 as 0.0."""
    v = float(v)
    return math.copysign(_FLOAT_MAX, v) if math.isinf(v) else v + 0.0


@dataclass(frozen=True)
class Copy:
    """One copy of a run (an archive row, or a run of the store), as two copies are compared."""
    identity: str
    experiment: str
    name: str
    status: str
    start: int
    end: int | None
    params: tuple[tuple[str, str], ...]
    tags: tuple[tuple[str, str], ...]                      # neither MLflow's own nor SOURCE_TAG
    metrics: tuple[tuple[str, int, int, str], ...]         # (key, step, timestamp, repr(value)), sorted
    origin: str                                            # this copy's run id

    @cached_property
    def digest(self) -> str:
        content = [self.experiment, self.name, self.status, self.start, self.end, self.params, self.tags, self.metrics]
        return hashlib.sha256(json.dumps(content).encode()).hexdigest()

    def order(self) -> tuple[int, int, int, str]:
        """The total order of copies of one run: the greatest is kept (:mod:`dpnlab.store.archive`)."""
        return RANK[self.status], len(self.metrics), -1 if self.end is None else self.end, self.digest


def canonical_copy(identity: str, info: dict, params: dict, tags: dict, metrics: Iterable[tuple], origin: str) -> Copy:
    """A :class:`Copy` in canonical form: paths portable, empty values and MLflow's tags left out."""
    keep = lambda d: tuple(sorted((k, portable(v)) for k, v in d.items() if v != ""))
    tags = {k: v for k, v in tags.items() if k != SOURCE_TAG and not k.startswith("mlflow.")}
    rows = tuple(sorted({(k, int(s), int(t), repr(_value(v))) for k, s, t, v in metrics}))
    return Copy(identity, info["experiment"], info["name"], info["status"], info["start"], info["end"],
                keep(params), keep(tags), rows, origin)


# ---------------------------------------------------------------------------------- reading
def _bad(path: Path, line: int, what: str) -> ConfigError:
    return ConfigError(f"import: {path} line {line}: {what}")


def _ms(path: Path, line: int, col: str, text: str, required: bool) -> int | None:
    """A time in ms (``1797479651511``, or ``1797479651511.0`` as older archives wrote it)."""
    if text == "" and not required:
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value != int(value) or value < 0:
        raise _bad(path, line, f"{col} {text!r} is not a time in ms")
    return int(value)


def _run_rows(path: Path) -> list[tuple[int, dict[str, str]]]:
    """(line, row) of every row of a runs.csv, each row complete and checked."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"import: {path} is not a UTF-8 CSV file") from None
    except OSError as err:
        raise ConfigError(f"import: {path} is not readable ({err.strerror or err})") from None
    if text and not text.endswith("\n"):
        raise _bad(path, text.count("\n") + 1, "the file ends inside this row (cut short: no final newline)")
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    rows, seen = [], {}
    try:
        header = next(reader, [])
        missing = [c for c in RUN_COLUMNS if c not in header]
        if missing:
            raise ConfigError(f"import: {path} lacks the column(s) {', '.join(missing)}")
        twice = sorted({c for c in header if header.count(c) > 1})
        if twice:
            raise ConfigError(f"import: {path} has the column(s) {', '.join(twice)} twice")
        start = reader.line_num + 1
        for fields in reader:
            line, start = start, reader.line_num + 1
            if not fields:
                continue
            if len(fields) != len(header):
                raise _bad(path, line, f"{len(fields)} fields, the header has {len(header)} (a row cut short?)")
            row = dict(zip(header, fields))
            for col in ("run_id", "experiment", "run_name", "mlflow_status"):
                if row[col] == "":
                    raise _bad(path, line, f"{col} is empty")
            if row["mlflow_status"] not in STATUSES:
                raise _bad(path, line, f"mlflow_status {row['mlflow_status']!r} is not an MLflow status "
                                       f"({', '.join(STATUSES)})")
            row["start_time"] = _ms(path, line, "start_time", row["start_time"], True)
            row["end_time"] = _ms(path, line, "end_time", row["end_time"], False)
            if row["run_id"] in seen:
                raise _bad(path, line, f"run_id {row['run_id']} again (line {seen[row['run_id']]})")
            seen[row["run_id"]] = line
            rows.append((line, row))
    except csv.Error as err:
        raise _bad(path, reader.line_num, f"not CSV ({err})") from None
    return rows


def _metric_table(path: Path, known: set[str]) -> pd.DataFrame:
    """metrics.csv.gz, every row complete and typed (step, timestamp int; value float)."""
    import pandas as pd
    try:
        table = pd.read_csv(path, dtype=str, keep_default_na=False, compression="gzip", encoding="utf-8")
    except pd.errors.ParserError as err:
        m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(err))
        if m:
            raise _bad(path, int(m[2]), f"{m[3]} fields, the header has {m[1]}") from None
        raise ConfigError(f"import: {path} is not CSV ({str(err).splitlines()[0]})") from None
    except (OSError, EOFError, ValueError) as err:   # not gzip, cut short, not UTF-8, empty
        raise ConfigError(f"import: {path} is not a gzip-compressed CSV file ({str(err).splitlines()[0]})") from None
    missing = [c for c in METRIC_COLUMNS if c not in table.columns]
    if missing:
        raise ConfigError(f"import: {path} lacks the column(s) {', '.join(missing)}")
    integer = lambda s: s.str.fullmatch(r"-?\d{1,18}")
    number = lambda s: (s == "") | pd.to_numeric(s, errors="coerce").notna() | s.str.lower().isin(["nan", "-nan"])
    checks = (("run_id", lambda s: s.isin(known), f"is not a run_id of {RUNS}"), ("key", lambda s: s != "", "is empty"),
              ("step", integer, "is not an integer"), ("value", number, "is not a number"),
              ("timestamp", integer, "is not an integer"))
    faults = []
    for col, ok, what in checks:
        bad = ~ok(table[col]).fillna(False).astype(bool)
        if bad.any():
            i = int(bad.to_numpy().argmax())
            faults.append((i, [c for c, _, _ in checks].index(col), f"{col} {table[col].iloc[i]!r} {what}"))
    if faults:
        i, _, what = min(faults)
        raise _bad(path, i + 2, what + (" (a row cut short?)" if "''" in what else ""))
    table["value"] = table["value"].replace("", "nan").astype(float)
    return table.astype({"step": "int64", "timestamp": "int64"})


def read(folder: Path) -> list[Copy]:
    """Every run of one archive folder as a :class:`Copy`; a ConfigError naming the file (and
    line) of the first fault, before anything is written anywhere."""
    for name in (RUNS, METRICS):
        if not (folder / name).is_file():
            raise ConfigError(f"import: no {name} in {folder} (a folder written by dpnlab report)")
    rows = _run_rows(folder / RUNS)
    metrics = _metric_table(folder / METRICS, {row["run_id"] for _, row in rows})
    by_run = {rid: list(zip(g["key"], g["step"].tolist(), g["timestamp"].tolist(), g["value"].tolist()))
              for rid, g in metrics.groupby("run_id", sort=False)}
    copies = []
    for _, row in rows:
        info = {"experiment": row["experiment"], "name": row["run_name"], "status": row["mlflow_status"],
                "start": row["start_time"], "end": row["end_time"]}
        params = {k.removeprefix("params."): v for k, v in row.items() if k.startswith("params.")}
        tags = {k.removeprefix("tags."): v for k, v in row.items() if k.startswith("tags.")}
        copies.append(canonical_copy(tags.get(SOURCE_TAG) or row["run_id"], info, params, tags,
                            by_run.get(row["run_id"], []), row["run_id"]))
    return copies
