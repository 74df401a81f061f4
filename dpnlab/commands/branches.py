"""``dpnlab branches <source>``: the branch table — what each variant did from the same checkpoint.

Every run tagged ``dpnlab.branch_of=<source>`` (``dpnlab train branch=...``:
:mod:`dpnlab.jobs.branch`) is one row: its variant (the params that differ from the
source's, bookkeeping keys left out: :data:`NOT_VARIANT`), and from its per-target-update
diagnostics (:mod:`dpnlab.diagnostics`) how fast its preferences grew, its last-epoch loss at
its first and last target update, the epochs it ran and whether it diverged. Beside the
branches of each checkpoint iteration, the source itself over the same samples: the row of no
change, which the variants are read against.

*growth* (:func:`dpnlab.reporting.stability.growth`, also the results page's) is the
geometric mean, over the run's consecutive target updates, of the ratio of
max(|update/out_min|, |update/out_max|) from one to the next: (m_last / m_first)^(1/(n−1)).
A runaway grows by 1.1–1.3 per target update (docs/runaway.md); the stable value scale, ≈ 1.

Arguments: the source (its MLflow run id, its run dir or a checkpoint in it),
``tracking.uri=`` (default: the store its ``job.json`` names, else ``runs/mlflow.db``) and
``out=`` (default ``runs/branches/<source run id>/``), where ``branches.csv`` and
``branches.md`` go, beside the archive of the source and its branches (``runs.csv``,
``metrics.csv.gz``: :func:`write_archive`). Bad input: one line, exit 2, nothing written. The output depends only on
the store's contents (rows sorted, no times).
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import pandas as pd

from dpnlab import console
from dpnlab.commands import report
from dpnlab.config import Config, to_flat_params
from dpnlab.diagnostics import PREFIX
from dpnlab.errors import ConfigError
from dpnlab.jobs.branch import BRANCH_ITERATION, BRANCH_OF, BRANCH_SAMPLES
from dpnlab.reporting.stability import growth
from dpnlab.rundir import JOB
from dpnlab.store import archive, lookup
from dpnlab.store.tracking import default_uri, open_store, runs_root
from dpnlab.value_checks import key_values

KNOWN = ("tracking.uri", "out")
#: params that say where, how long and with which bookkeeping a run ran: never a variant
NOT_VARIANT = {"branch", "resume", "iterations", "threads", "device", "flush_denormal", "note", "keep_checkpoints",
               "learn.stack", "learn.parallel_seeds"}
NOT_VARIANT_GROUPS = ("tracking.", "report.", "demo.")
SERIES = ("out_min", "out_max", "loss_last", "epochs", "samples")
COLUMNS = ["iteration", "variant", "run", "status", "diverged", "target_updates", "growth", "loss_first",
           "loss_last", "epochs"]
SOURCE = "(source: no change)"


def _source(target: str, uri: str | None) -> tuple[str, str]:
    """(run id, store URI) of the source named by its run id, its run dir or a file in it."""
    path = Path(target)
    if path.exists():
        job = (path if path.is_dir() else path.parent) / JOB
        try:
            meta = json.loads(job.read_text())
            run_id = meta["run_id"]
        except (OSError, ValueError, KeyError, TypeError):
            raise ConfigError(f"branches: {target}: no readable {job.name} there (not a dpnlab run dir)") from None
        if not run_id:
            raise ConfigError(f"branches: {target}: the run has no MLflow run yet ({job})")
        return run_id, uri or meta.get("tracking_uri") or default_uri()
    if re.fullmatch(r"[0-9a-f]{32}", target):
        return target, uri or default_uri()
    raise ConfigError(f"branches: {target}: no such run dir or file, and not an MLflow run id")


def _search(client, filter_string: str) -> list:
    ids = [e.experiment_id for e in client.search_experiments()]
    found, token = [], None
    while ids:
        page = client.search_runs(ids, filter_string, max_results=1000, page_token=token)
        found += list(page)
        token = page.token
        if not token:
            break
    return found


def _history(client, run_id: str) -> pd.DataFrame:
    """The run's ``update/`` series, one row per target update (index = its MLflow step)."""
    cols = {}
    for name in SERIES:
        points = client.get_metric_history(run_id, PREFIX + name)
        cols[name] = pd.Series({m.step: m.value for m in points}, dtype=float)
    return pd.DataFrame(cols).sort_index()


def _row(iteration: int, variant: str, run, updates: pd.DataFrame) -> dict:
    loss = updates["loss_last"].dropna()
    status = run.data.tags.get("status") or run.info.status.lower()
    return {"iteration": iteration, "variant": variant, "run": run.info.run_id, "status": status,
            "diverged": "yes" if status == "diverged" else "no", "target_updates": int(len(updates)),
            "growth": growth(updates), "loss_first": float(loss.iloc[0]) if len(loss) else math.nan,
            "loss_last": float(loss.iloc[-1]) if len(loss) else math.nan,
            "epochs": float(updates["epochs"].mean()) if updates["epochs"].notna().any() else math.nan}


def variant(params: dict[str, str], source: dict[str, str], defaults: dict[str, str]) -> str:
    """The params that differ from the source's (a key the source predates: from the default)."""
    keys = sorted(k for k in params if k not in NOT_VARIANT and not k.startswith(NOT_VARIANT_GROUPS))
    diff = [f"{k}={params[k]}" for k in keys if params[k] != source.get(k, defaults.get(k, params[k]))]
    return ", ".join(diff) or "(none)"


def branch_table(client, source_id: str) -> pd.DataFrame:
    """One row per branch of ``source_id``, and per checkpoint iteration the source's own row."""
    source = client.get_run(source_id)
    branches = _search(client, f"tags.`{BRANCH_OF}` = '{source_id}'")
    defaults = to_flat_params(Config())
    rows, windows = [], {}
    for run in branches:
        k = int(run.data.tags.get(BRANCH_ITERATION, -1))
        updates = _history(client, run.info.run_id)
        rows.append(_row(k, variant(run.data.params, source.data.params, defaults), run, updates))
        start = float(run.data.tags.get(BRANCH_SAMPLES, "nan"))
        lo, hi = windows.get(k, (start, -math.inf))
        windows[k] = (lo, max(hi, updates["samples"].max() if len(updates) else -math.inf))
    if branches:
        src = _history(client, source_id)
        for k, (lo, hi) in windows.items():   # the source's target updates over the branches' samples
            rows.append(_row(k, SOURCE, source, src[(src["samples"] > lo) & (src["samples"] <= hi)]))
    table = pd.DataFrame(rows, columns=COLUMNS)
    if len(table):
        order = table.assign(_b=table["variant"] != SOURCE).sort_values(["iteration", "_b", "variant", "run"])
        table = order.drop(columns="_b").reset_index(drop=True)
    return table


def _shown(table: pd.DataFrame) -> list[dict]:
    """The rows as printed and in branches.md: numbers to 4 significant digits, loss first → last."""
    fmt = lambda v: "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4g}"
    return [{"iteration": r["iteration"], "variant": r["variant"], "run": r["run"], "status": r["status"],
             "diverged": r["diverged"], "target updates": r["target_updates"], "growth": fmt(r["growth"]),
             "loss_last first → last": f"{fmt(r['loss_first'])} → {fmt(r['loss_last'])}",
             "epochs": fmt(r["epochs"])} for r in table.to_dict("records")]


def markdown(table: pd.DataFrame, source_id: str) -> str:
    rows = _shown(table)
    head = [f"# Branches of MLflow run {source_id}", "",
            "- one row per run tagged `dpnlab.branch_of`; `(source: no change)`: the source over the same samples",
            "- `variant`: the params that differ from the source's",
            "- `growth`: of the preferences' size, the geometric mean over consecutive target updates of the "
            "ratio of max(|update/out_min|, |update/out_max|)",
            "- `loss_last first → last`: update/loss_last, the last epoch's loss, at the first and the last "
            "target update; `epochs`: mean of update/epochs", ""]
    body = pd.DataFrame(rows).to_markdown(index=False) if rows else "(no branches)"
    return "\n".join(head) + "\n" + body + "\n"


def write_archive(client, run_ids: list[str], out: Path) -> list[Path]:
    """The source's and the branches' runs as an archive beside the table (``runs.csv``,
    ``metrics.csv.gz``, as a report writes one): the table is committed with the runs it was
    computed from, and ``dpnlab import <out>`` puts them into any store to rebuild it."""
    runs, _ = report.load(client, [client.get_run(run_id) for run_id in run_ids])
    return archive.write(out, client, runs)


def main(argv: list[str]) -> int:
    try:
        positional = [a for a in argv if "=" not in a]
        if len(positional) != 1:
            raise ConfigError("branches: give one source run (its MLflow run id or run dir): "
                              "dpnlab branches <source> [tracking.uri=...] [out=DIR]")
        opts = dict(key_values([a for a in argv if "=" in a], KNOWN, "branches"))
        source_id, uri = _source(positional[0], opts.get("tracking.uri"))
        lookup.check_store(uri, source_id, key="branches")
        client = open_store(uri)
        table = branch_table(client, source_id)
        if not len(table):
            raise ConfigError(f"branches: no run in {uri} is tagged {BRANCH_OF}={source_id} "
                              "(start one: dpnlab train branch=<its checkpoint> <change>)")
        out = Path(opts.get("out") or runs_root() / "branches" / source_id)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"out: {out} is a file, not a folder")
    except ConfigError as err:
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "branches.csv", index=False)
    (out / "branches.md").write_text(markdown(table, source_id))
    write_archive(client, sorted({source_id, *table["run"]}), out)
    shown = [r | {"run": r["run"][:8]} for r in _shown(table)]   # the files have the whole id
    console.console.print(console.table(f"branches of {source_id} ({len(table)} rows)", shown, list(shown[0])))
    console.console.print(f"branches: {out / 'branches.md'}, {out / 'branches.csv'}")
    return 0
