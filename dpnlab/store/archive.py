"""A report's runs as plain files beside its figures, and loading such files into a store.

Why: the MLflow store lives on the machine that trained (``runs/mlflow.db``, never committed);
the figures, summaries and claims committed under ``docs/results/`` are drawn from it. When
that machine is gone, so is every run behind them. So ``dpnlab report`` and ``dpnlab claims``
also write the runs they drew from (:func:`write`):

- ``runs.csv``: one row per run: ``run_id``, ``experiment``, ``run_name``, ``mlflow_status``,
  ``start_time``, ``end_time`` (ms), then every param as ``params.<key>`` and every tag but
  MLflow's own as ``tags.<key>``;
- ``metrics.csv.gz``: every metric history of those runs (``run_id, key, step, value,
  timestamp``), values written exactly (float repr round-trips); gzip without a timestamp, so
  the same runs give the same bytes.

No path of the machine travels: an absolute path in a param or tag (``tracking.uri``, the
``out_dir``/``sweep_dir``/``group_dir`` tags, ``demo_source``, ``resume``, overrides) is kept
from its last ``runs`` folder on (``runs/sweeps/…``, the project's home of stores, sweeps and
demos), else as ``<abs>/<name>`` (:func:`portable`). Import applies the same rule to archives
written before, so a copy never differs from another only by where it was made.

``dpnlab import DIR...`` (:func:`import_dirs`) is idempotent and order-independent:

- **Identity**: a run is its *original* id: the ``dpnlab.source_run`` tag when the row has one
  (a run that was itself imported, then archived again), else its ``run_id``. Every created run
  carries that tag, so an identity survives any number of export/import rounds, and copies of
  one identity in one folder, in several folders, or in the store are copies of one run.
- **Which copy is kept**: of all copies of an identity (the folders' and the store's active
  ones) the greatest by :meth:`Copy.order`: (status rank FINISHED > FAILED = KILLED > RUNNING =
  SCHEDULED, metric rows, end time, content digest). A run's snapshots only grow in time (metric
  rows are never removed, every end moves ``end_time`` on), so among copies of equal status the
  later snapshot wins; a finished run beats a snapshot taken while it ran or after a resume that
  never ended; the digest (sha256 of the copy's content) makes the order total, so the kept copy
  is a function of the *set* of copies seen, whatever the order of folders or repeats. A better
  copy is created first, then the store's older copies deleted (``delete_run``: readers search
  active runs only), so an interrupted import never loses a run. A run trained in this store (no
  ``dpnlab.source_run`` tag) is never replaced: it has artifacts and checkpoints a copy lacks.
- **Validation**: every folder is read and checked whole before the store is opened (or
  created), by :mod:`dpnlab.store.archive_read`; the first fault is one ConfigError naming the
  file and its line, and the store stays exactly as it was.

Not carried: artifacts (checkpoints, logs) and the parent-run link (``mlflow.parentRunId``;
the ``sweep_id`` tag that ``report.sweep`` also reads is kept); a param or tag with an empty
value (the CSV cannot tell it from a missing one).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from mlflow.exceptions import MlflowException

from dpnlab.errors import ConfigError
from dpnlab.store.archive_read import (
    METRIC_COLUMNS,
    METRICS,
    RANK,
    RUN_COLUMNS,
    RUNS,
    SOURCE_TAG,
    Copy,
    canonical_copy,
    portable,
    read,
)
from dpnlab.store.tracking import Tracker, open_store, resolve_uri

if TYPE_CHECKING:
    import pandas as pd
    from mlflow.tracking import MlflowClient

#: MLflow's limits for one log_batch call
PARAMS_PER_CALL, METRICS_PER_CALL = 100, 1000
_GZIP = {"method": "gzip", "mtime": 0}


# ---------------------------------------------------------------------------------- writing
def run_table(runs: pd.DataFrame) -> pd.DataFrame:
    """The archive's columns of a report's runs table (what :func:`dpnlab.commands.report.load` read
    from the store; derived columns such as ``state`` or ``variant`` are recomputed on import),
    paths made :func:`portable`, times as integer ms."""
    import pandas as pd
    cols = [c for c in runs.columns if c in RUN_COLUMNS or c.startswith(("params.", "tags."))]
    table = runs[cols].sort_values("run_id", kind="stable").reset_index(drop=True)
    for c in cols:
        if c.startswith(("params.", "tags.")):
            table[c] = table[c].map(lambda v: portable(v) if isinstance(v, str) else v)
        elif c in ("start_time", "end_time"):
            table[c] = pd.to_numeric(table[c], errors="coerce").astype("Int64")
    return table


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


def identities(runs: pd.DataFrame) -> dict[str, str]:
    """Store run id -> identity (its ``dpnlab.source_run`` tag, else the id itself) of a report's runs."""
    tag = f"tags.{SOURCE_TAG}"
    if tag not in runs:
        return dict(zip(runs["run_id"], runs["run_id"]))
    return dict(zip(runs["run_id"], runs[tag].where(runs[tag].notna() & (runs[tag] != ""), runs["run_id"])))


def write(out: Path, client: MlflowClient, runs: pd.DataFrame) -> list[Path]:
    """``runs.csv`` and ``metrics.csv.gz`` of the report's runs into ``out``, each run under its
    identity (:func:`identities`): an imported run gets a new id in every store, its identity
    stays, so a report rebuilt from an import writes the same bytes (and the rows in the same order)."""
    table = run_table(runs)
    every = {run_id: client.get_run(run_id).data.metrics.keys() for run_id in table["run_id"]}
    metrics = histories(client, every)
    ident = identities(table)
    table = table.assign(run_id=table["run_id"].map(ident)).sort_values("run_id", kind="stable")
    metrics = metrics.assign(run_id=metrics["run_id"].map(ident))
    table.to_csv(out / RUNS, index=False)
    metrics.sort_values(["run_id", "key", "step", "timestamp"], kind="stable").to_csv(
        out / METRICS, index=False, na_rep="nan", compression=_GZIP)
    return [out / RUNS, out / METRICS]


# ---------------------------------------------------------------------------------- the store
def _held(client: MlflowClient, identities: dict[str, str]) -> dict[str, list]:
    """identity -> the store's active runs of it (deleted ones are no copy: readers skip them).
    ``identities``: id -> identity, also for the archives' own ids of imported copies, so that a
    copy tagged with such an id (an import that overwrote the tag) is seen as what it is."""
    from mlflow.entities import ViewType
    exp_ids = [e.experiment_id for e in client.search_experiments()]
    held: dict[str, list] = {}
    token = None
    while exp_ids:
        page = client.search_runs(exp_ids, "", run_view_type=ViewType.ACTIVE_ONLY, max_results=1000, page_token=token)
        for r in page:
            identity = identities.get(r.data.tags.get(SOURCE_TAG) or r.info.run_id)
            if identity is not None:
                held.setdefault(identity, []).append(r)
        token = page.token
        if not token:
            break
    return held


def _stored(client: MlflowClient, run, identity: str, experiments: dict[str, str]) -> Copy:
    info = {"experiment": experiments.get(run.info.experiment_id, run.info.experiment_id), "name": run.info.run_name,
            "status": run.info.status, "start": run.info.start_time, "end": run.info.end_time}
    metrics = [(k, m.step, m.timestamp, m.value) for k in run.data.metrics for m in
               client.get_metric_history(run.info.run_id, k)]
    return canonical_copy(identity, info, run.data.params, run.data.tags, metrics, run.info.run_id)


def _create(client: MlflowClient, exp_id: str, copy: Copy) -> str:
    """``copy`` as a new run of ``exp_id`` tagged with its identity; its id. Status and both
    times as archived (MLflow would put *now* in a missing time)."""
    from mlflow.entities import Metric, Param
    tags = dict(copy.tags) | {SOURCE_TAG: copy.identity}
    run_id = client.create_run(exp_id, start_time=copy.start, tags=tags, run_name=copy.name).info.run_id
    params = [Param(k, v) for k, v in copy.params]
    for i in range(0, len(params), PARAMS_PER_CALL):
        client.log_batch(run_id, params=params[i:i + PARAMS_PER_CALL])
    values = [Metric(k, float(v), t, s) for k, s, t, v in copy.metrics]
    for i in range(0, len(values), METRICS_PER_CALL):
        client.log_batch(run_id, metrics=values[i:i + METRICS_PER_CALL])
    if copy.end is not None:   # also a run RUNNING again after a resume keeps its last end time
        client.set_terminated(run_id, status="FINISHED" if RANK[copy.status] == 0 else copy.status, end_time=copy.end)
    if copy.end is None or RANK[copy.status] == 0:
        client.update_run(run_id, status=copy.status)   # keeps end_time as it is
    return run_id


def import_dirs(uri: str | None, folders: list[Path]) -> list[tuple[Path, int, int, int]]:
    """Load the archive folders into the store at ``uri`` (created if missing), keeping the best
    copy of each run (module docstring); returns per folder (folder, runs imported, older copies
    it replaced in the store, rows not imported: a copy as good or better is in the store or
    in the folders given). Every folder is read and checked before the store is opened."""
    archives = [(folder, read(folder)) for folder in folders]
    best: dict[str, tuple[Copy, int]] = {}
    for i, (_, copies) in enumerate(archives):
        for c in copies:
            if c.identity not in best or c.order() > best[c.identity][0].order():
                best[c.identity] = (c, i)
    uri = resolve_uri(uri)
    try:
        client = open_store(uri)
        held = _held(client, {c.origin: c.identity for _, copies in archives for c in copies} | {i: i for i in best})
    except MlflowException as err:
        raise ConfigError(f"tracking.uri: {uri} is not an MLflow store MLflow can open "
                          f"({str(err.message).splitlines()[0]})") from None
    except OSError as err:
        raise ConfigError(f"tracking.uri: cannot create or open the store {uri} ({err.strerror or err})") from None
    experiments = {e.experiment_id: e.name for e in client.search_experiments()}
    exp_ids: dict[str, str] = {}
    created, replaced = [0] * len(archives), [0] * len(archives)
    for identity in sorted(best):
        copy, i = best[identity]
        runs = held.get(identity, [])
        if any(SOURCE_TAG not in r.data.tags for r in runs):
            continue                                   # trained in this store: never replaced
        stored = [_stored(client, r, identity, experiments) for r in runs]
        keep = max(stored, key=Copy.order, default=None)
        if keep is None or copy.order() > keep.order():
            if copy.experiment not in exp_ids:
                exp_ids[copy.experiment] = Tracker(uri, copy.experiment).experiment_id()
            _create(client, exp_ids[copy.experiment], copy)
            created[i] += 1
            keep = None
        for run, old in zip(runs, stored):             # the better copy exists first: nothing is lost
            if old is not keep:
                client.delete_run(old.origin)
                replaced[i] += 1
            elif run.data.tags[SOURCE_TAG] != identity:   # tagged by an import that overwrote the tag
                client.set_tag(old.origin, SOURCE_TAG, identity)
    return [(folder, created[i], replaced[i], len(copies) - created[i]) for i, (folder, copies) in enumerate(archives)]
