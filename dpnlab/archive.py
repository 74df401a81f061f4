"""A report's runs as plain files beside its figures, and loading such files into a store.

Why: the MLflow store lives on the machine that trained (``runs/mlflow.db``, never committed);
the figures, summaries and claims committed under ``docs/results/`` are drawn from it. When
that machine is gone, so is every run behind them: a later report over several experiments,
the claims table, a colleague's MLflow UI cannot be rebuilt from the repository. So
``dpnlab report`` also writes the runs it drew from (:func:`write`):

- ``runs.csv``: one row per run: ``run_id``, ``experiment``, ``run_name``, ``mlflow_status``,
  ``start_time``, ``end_time`` (ms), then every param as ``params.<key>`` and every tag but
  MLflow's own as ``tags.<key>``, all as the text the store holds;
- ``metrics.csv.gz``: every metric history of those runs (``run_id, key, step, value,
  timestamp``), values written exactly (float repr round-trips); gzip without a timestamp, so
  the same runs give the same bytes.

``dpnlab import DIR... [tracking.uri=...]`` (:func:`import_dirs`) creates the runs in a store:
same experiment names, params, tags, metric histories, status and times; each new run is
tagged ``dpnlab.source_run`` with its original id, and a run already there (by that tag or by
its id) is skipped, so importing twice adds nothing. Not carried: artifacts (checkpoints,
logs) and the parent-run link (``mlflow.parentRunId``; the ``sweep_id`` tag that
``report.sweep`` also reads is kept).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from dpnlab.config import ConfigError
from dpnlab.tracking import Tracker, open_store, resolve_uri

if TYPE_CHECKING:
    import pandas as pd
    from mlflow.tracking import MlflowClient

RUNS = "runs.csv"
METRICS = "metrics.csv.gz"
RUN_COLUMNS = ("run_id", "experiment", "run_name", "mlflow_status", "start_time", "end_time")
METRIC_COLUMNS = ("run_id", "key", "step", "value", "timestamp")
SOURCE_TAG = "dpnlab.source_run"
#: MLflow's limits for one log_batch call
PARAMS_PER_CALL, METRICS_PER_CALL = 100, 1000
_GZIP = {"method": "gzip", "mtime": 0}


def run_table(runs: pd.DataFrame) -> pd.DataFrame:
    """The archive's columns of a report's runs table (what :func:`dpnlab.report.load` read
    from the store; derived columns such as ``state`` or ``variant`` are recomputed on import)."""
    cols = [c for c in runs.columns if c in RUN_COLUMNS or c.startswith(("params.", "tags."))]
    return runs[cols].sort_values("run_id", kind="stable").reset_index(drop=True)


def histories(client: MlflowClient, keys: dict[str, Iterable[str]]) -> pd.DataFrame:
    """The histories of ``keys`` (run id -> metric keys), one row per logged value, sorted by
    run, key, step and time (the report's metrics table and the archive's file alike)."""
    import pandas as pd
    rows = []
    for run_id, run_keys in keys.items():
        for key in sorted(run_keys):
            rows += [(run_id, key, m.step, m.value, m.timestamp) for m in client.get_metric_history(run_id, key)]
    table = pd.DataFrame(rows, columns=list(METRIC_COLUMNS))
    return table.sort_values(["run_id", "key", "step", "timestamp"], kind="stable").reset_index(drop=True)


def write(out: Path, client: MlflowClient, runs: pd.DataFrame) -> list[Path]:
    """``runs.csv`` and ``metrics.csv.gz`` of the report's runs into ``out``."""
    table = run_table(runs)
    table.to_csv(out / RUNS, index=False)
    every = {run_id: client.get_run(run_id).data.metrics.keys() for run_id in table["run_id"]}
    histories(client, every).to_csv(out / METRICS, index=False, compression=_GZIP)
    return [out / RUNS, out / METRICS]


# ---------------------------------------------------------------------------------- reading
def read(folder: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(runs, metrics) of one archive folder; a ConfigError naming the file where it is
    missing or lacks a column."""
    import pandas as pd
    tables = []
    for name, cols, kwargs in ((RUNS, RUN_COLUMNS, {"dtype": str, "keep_default_na": False}),
                               (METRICS, METRIC_COLUMNS, {"dtype": {"run_id": str, "key": str}})):
        path = folder / name
        if not path.is_file():
            raise ConfigError(f"import: no {name} in {folder} (a folder written by dpnlab report)")
        try:
            table = pd.read_csv(path, **kwargs)
        except (ValueError, OSError, EOFError) as err:
            raise ConfigError(f"import: {path} is not readable ({str(err).splitlines()[0]})") from None
        missing = [c for c in cols if c not in table.columns]
        if missing:
            raise ConfigError(f"import: {path} lacks the column(s) {', '.join(missing)}")
        tables.append(table)
    runs, metrics = tables
    unknown = sorted(set(metrics["run_id"]) - set(runs["run_id"]))
    if unknown:
        raise ConfigError(f"import: {folder / METRICS} has metrics of run(s) not in {RUNS}: {', '.join(unknown[:3])}")
    return runs, metrics


def _ms(text: str) -> int | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return None if math.isnan(value) else int(value)


def _present(client: MlflowClient, exp_id: str) -> set[str]:
    """Ids this experiment already holds (active runs: a deleted one may be imported again): its
    runs' own and those they were imported from."""
    from mlflow.entities import ViewType
    have, token = set(), None
    while True:
        page = client.search_runs([exp_id], "", run_view_type=ViewType.ACTIVE_ONLY, max_results=1000, page_token=token)
        for r in page:
            have |= {r.info.run_id, r.data.tags.get(SOURCE_TAG, r.info.run_id)}
        token = page.token
        if not token:
            return have


def _create(client: MlflowClient, exp_id: str, row: dict, metrics: pd.DataFrame) -> str:
    """One archived run as a new run of ``exp_id``; its id."""
    from mlflow.entities import Metric, Param
    tags = {k.removeprefix("tags."): v for k, v in row.items() if k.startswith("tags.") and v != ""}
    tags[SOURCE_TAG] = row["run_id"]
    run = client.create_run(exp_id, start_time=_ms(row["start_time"]), tags=tags, run_name=row["run_name"] or None)
    run_id = run.info.run_id
    params = [Param(k.removeprefix("params."), v) for k, v in row.items() if k.startswith("params.") and v != ""]
    for i in range(0, len(params), PARAMS_PER_CALL):
        client.log_batch(run_id, params=params[i:i + PARAMS_PER_CALL])
    values = [Metric(k, float(v), int(t), int(s)) for k, s, v, t in
              metrics[["key", "step", "value", "timestamp"]].itertuples(index=False)]
    for i in range(0, len(values), METRICS_PER_CALL):
        client.log_batch(run_id, metrics=values[i:i + METRICS_PER_CALL])
    status = row["mlflow_status"] or "FINISHED"
    if status != "RUNNING":
        client.set_terminated(run_id, status=status, end_time=_ms(row["end_time"]))
    return run_id


def import_dirs(uri: str | None, folders: list[Path]) -> list[tuple[Path, int, int]]:
    """Load each archive folder into the store at ``uri`` (created if missing); returns
    (folder, runs created, runs skipped as already there) per folder. Every folder is read and
    checked before the store is touched."""
    import pandas as pd
    archives = [(folder, *read(folder)) for folder in folders]
    uri = resolve_uri(uri)
    client = open_store(uri)
    done = []
    for folder, runs, metrics in archives:
        created = skipped = 0
        by_run = dict(tuple(metrics.groupby("run_id", sort=False)))
        for name, rows in runs.groupby("experiment", sort=True):
            exp_id = Tracker(uri, name).experiment_id()
            have = _present(client, exp_id)
            for row in rows.to_dict("records"):
                if row["run_id"] in have:
                    skipped += 1
                    continue
                _create(client, exp_id, row, by_run.get(row["run_id"], pd.DataFrame(columns=list(METRIC_COLUMNS))))
                have.add(row["run_id"])
                created += 1
        done.append((folder, created, skipped))
    return done
