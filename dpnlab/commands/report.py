"""``dpnlab report``: figures and tables from the MLflow store, and an MLflow run that keeps them.

MLflow's UI shows runs one by one; what it cannot do is aggregate seeds with interval
estimates. This command selects runs (``report.experiment``, ``report.sweep``,
``report.filter``, ANDed), loads them once into two DataFrames (:func:`load`), and hands only
those to :mod:`dpnlab.reporting.plots`, so aggregation and drawing are testable without a
store. Output: ``curves.png``, ``eta.png``, ``bellman.png``, ``epochs.png``, ``summary.csv``,
``summary.md``, and the runs they were drawn from (``runs.csv``, ``metrics.csv.gz``:
:mod:`dpnlab.store.archive`, which ``dpnlab import`` loads into another store) in ``report.out``
(default ``runs/reports/<timestamp>/``), also logged as artifacts of a run of its own in the
experiment ``reports``. Bad arguments, a missing store or an empty
selection are one line on stderr, exit code 2, and nothing written.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dpnlab import console
from dpnlab.config import ReportConfig
from dpnlab.errors import ConfigError
from dpnlab.reporting import aggregate
from dpnlab.reporting.aggregate import METRIC_KEYS, summarize
from dpnlab.reporting.plots import FIGURES, notes
from dpnlab.rundir import existing_parent, stamped_dir
from dpnlab.store import archive
from dpnlab.store.lookup import read_parent
from dpnlab.store.sqlite_store import sqlite_path
from dpnlab.store.tracking import Tracker, default_uri, git_commit, runs_root
from dpnlab.value_checks import key_values

if TYPE_CHECKING:   # pandas, matplotlib, scipy, mlflow are imported once the arguments are good
    import pandas as pd

REPORTS = "reports"                                   # the experiment of the report runs
TRACKING_KEYS = ("uri", "artifacts")                  # tracking.* keys the report reads
NOTE_KEYS = ("params.note", "params.preset_note", "tags.note", "tags.preset_note")


@dataclass
class Options:
    report: ReportConfig = field(default_factory=ReportConfig)
    uri: str | None = None
    artifacts: str | None = None


# ---------------------------------------------------------------------------------- arguments
def parse_args(argv: list[str]) -> Options:
    """``key=value`` arguments onto ``conf/report.yaml`` (the ``report`` section and the store's
    ``tracking.uri``/``tracking.artifacts``, which it takes from ``conf/tracking/store.yaml``).

    Values are taken verbatim (an MLflow filter string is full of quotes and ``=``, which
    Hydra's override grammar would try to parse); ``report.experiment`` may repeat or hold a
    comma-separated list. Types are checked by OmegaConf against :class:`ReportConfig`.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    base = _defaults()
    known = [f"report.{k}" for k in ReportConfig.__dataclass_fields__] + [f"tracking.{k}" for k in TRACKING_KEYS]
    report: dict[str, Any] = {}
    tracking: dict[str, Any] = {}
    experiments: list[str] = []
    for key, value in key_values(argv, known, "report"):
        section, name = key.split(".", 1)
        value_or_none = None if value.strip().lower() in ("", "null", "none") else value
        if key == "report.experiment":
            experiments += [e.strip() for e in value.split(",") if e.strip()]
        elif key == "report.by":
            report["by"] = [b.strip() for b in value.split(",") if b.strip()] or None
        elif section == "report":
            report[name] = value_or_none
        else:
            tracking[name] = value_or_none
    if experiments:
        report["experiment"] = experiments
    try:
        merged = OmegaConf.merge(OmegaConf.structured(ReportConfig), base["report"], report)
        cfg: ReportConfig = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", "") or "report"
        raise ConfigError(f"report.{key}: {str(getattr(err, 'msg', err)).splitlines()[0]}") from None
    if cfg.threshold is not None and not math.isfinite(cfg.threshold):
        raise ConfigError(f"report.threshold: must be a finite number, got {cfg.threshold!r}")
    tracking = {k: base["tracking"].get(k) for k in TRACKING_KEYS} | tracking
    return Options(cfg, tracking["uri"], tracking["artifacts"])


def _defaults() -> dict[str, dict]:
    """The ``report`` and ``tracking`` sections of the report's primary config ``conf/report.yaml``
    (defaults live in conf/ only), composed with Hydra's Compose API as :func:`dpnlab.cli.check_overrides` does."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module="dpnlab_conf", version_base=None):
            cfg = compose("report")
        return {k: OmegaConf.to_container(cfg[k], resolve=True) for k in ("report", "tracking")}
    finally:
        GlobalHydra.instance().clear()


# ---------------------------------------------------------------------------------- selection
def _client(uri: str):
    db = sqlite_path(uri)
    if db is not None and not db.is_file():   # MlflowClient would create an empty store here
        raise ConfigError(f"tracking.uri: no MLflow store at {db}")
    return Tracker(uri, REPORTS).client


def _search(client, experiment_ids: list[str], filter_string: str) -> list:
    """Every active run matching, page by page (MLflow caps one page)."""
    from mlflow.entities import ViewType
    runs, token = [], None
    while True:
        page = client.search_runs(experiment_ids, filter_string, run_view_type=ViewType.ACTIVE_ONLY,
                                  max_results=1000, page_token=token)
        runs += list(page)
        token = page.token
        if not token:
            return runs


def _sweep_parent(value: str) -> str | None:
    """``report.sweep`` given as a sweep dir: its parent run id (``parent.json``)."""
    parent = read_parent(Path(value)) if Path(value).is_dir() else None
    return parent["run_id"] if parent else None


def select(client, opts: Options) -> list:
    """The runs of the selection (learning runs only: sweep parents, reports and branches left out)."""
    from mlflow.exceptions import MlflowException
    cfg = opts.report
    if cfg.experiment:
        ids = []
        for name in cfg.experiment:
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise ConfigError(f"report.experiment: no experiment {name!r} in {client.tracking_uri}")
            ids.append(exp.experiment_id)
    else:
        ids = [e.experiment_id for e in client.search_experiments() if e.name != REPORTS]
    if not ids:
        return []
    user = (cfg.filter or "").strip()
    try:
        if cfg.sweep:
            sweep = _sweep_parent(cfg.sweep) or cfg.sweep.replace("'", "")
            found: dict[str, Any] = {}
            for tag in ("sweep_id", "mlflow.parentRunId"):
                where = " and ".join(f for f in (f"tags.`{tag}` = '{sweep}'", user) if f)
                found |= {r.info.run_id: r for r in _search(client, ids, where)}
            runs = list(found.values())
        else:
            runs = _search(client, ids, user)
    except MlflowException as err:
        raise ConfigError(f"report.filter: {str(err.message).splitlines()[0]}") from None
    runs = [r for r in runs if r.data.tags.get("dpnlab.kind") not in ("sweep", "report", "branch")]
    if cfg.sweep:
        dirs = {r.data.tags.get("sweep_dir") for r in runs if r.data.tags.get("sweep_dir")}
        if len(dirs) > 1:   # sweep ids are times of day: another day's sweep can share one
            print(f"dpnlab: warning: report.sweep={cfg.sweep} matches {len(dirs)} sweep dirs; "
                  "select one by its parent run id", file=sys.stderr)
    return runs


def _param(r, *names: str) -> Any:
    for n in names:
        if n in r.data.params:
            return r.data.params[n]
    return None


def _state(r) -> str:
    """One state per run, as it ended last: MLflow's status, with the ``status`` tag that every
    end (or resume) sets. A ``diverged`` tag from an earlier end does not outlive a resume that
    then FINISHED (the tag stays on the run; the status tag and the status moved on)."""
    status, tags = r.info.status, r.data.tags
    last = tags.get("status")
    if status in ("RUNNING", "SCHEDULED"):
        return "running"
    if status == "FINISHED" and last in (None, "", "finished"):
        return "finished"
    if last == "diverged" or (tags.get("diverged") and last in (None, "", "failed")):
        return "diverged"
    if status == "KILLED" or last == "killed":
        return "killed"
    if status == "FAILED" or last == "failed":
        return "failed"
    return "finished"


def load(client, runs: list) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(runs × group keys, state, params, tags) and the long table of metric histories."""
    import pandas as pd
    exp_names = {e.experiment_id: e.name for e in client.search_experiments()}
    rows = []
    for r in runs:
        row = {"run_id": r.info.run_id, "experiment": exp_names.get(r.info.experiment_id, r.info.experiment_id),
               "run_name": r.info.run_name, "mlflow_status": r.info.status, "state": _state(r),
               "task": _param(r, "task.name") or r.data.tags.get("task"),
               "n_dof": _param(r, "task.n_dof"), "algo": _param(r, "algo.name") or r.data.tags.get("algo"),
               "init": _param(r, "init.name") or r.data.tags.get("init") or "none",
               "eta": _param(r, "eta"), "seed": _param(r, "seed"),
               "diverged": r.data.tags.get("diverged", ""),
               "start_time": r.info.start_time, "end_time": r.info.end_time}
        row |= {f"params.{k}": v for k, v in r.data.params.items()}
        row |= {f"tags.{k}": v for k, v in r.data.tags.items() if not k.startswith("mlflow.")}
        row["note"] = next((row[k] for k in NOTE_KEYS if row.get(k) not in (None, "", "None")), None)
        rows.append(row)
    table = pd.DataFrame(rows)
    for col in ("n_dof", "eta", "seed"):
        table[col] = pd.to_numeric(table[col], errors="coerce")
    # one row order whatever the store's run ids (MLflow breaks start-time ties by id), so the
    # same runs imported into another store (dpnlab import) list and group alike
    table = table.sort_values(["experiment", "start_time", "run_name"], kind="stable").reset_index(drop=True)
    metrics = archive.histories(client, {r.info.run_id: [k for k in METRIC_KEYS if k in r.data.metrics] for r in runs})
    return table, metrics


def split_by(runs: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    """``report.by``: more group keys. Each run's values of ``keys`` (a param such as
    ``learn.gamma`` or ``task.zero_pose``, or ``note``) go into its ``variant``, so that runs of
    one algorithm that differ in them become separate groups, lines and rows (params that differ
    inside a group join it anyway: :func:`dpnlab.reporting.aggregate.prepare`)."""
    return prepare(runs, keys)[0]


def prepare(runs: pd.DataFrame, keys: list[str] | None = None,
            dedupe_keys: list[str] | None = None) -> tuple[pd.DataFrame, list[str]]:
    """:func:`dpnlab.reporting.aggregate.prepare` with a bad ``report.by`` key as a ConfigError."""
    try:
        return aggregate.prepare(runs, keys or [], dedupe_keys)
    except ValueError as err:
        raise ConfigError(str(err)) from None


def check_out(out: Path) -> None:
    """``report.out`` must be a folder that can be made (or is one): a ConfigError naming it
    otherwise, before anything is written or loaded."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"report.out: {out} exists and is not a folder")
    parent = existing_parent(out)
    if not parent.is_dir():
        raise ConfigError(f"report.out: {parent} is not a folder (in {out})")
    if not out.exists():
        try:   # a probe that leaves nothing behind: mkdir then rmdir the topmost missing folder
            top = out
            while top.parent != parent:
                top = top.parent
            top.mkdir()
            top.rmdir()
        except OSError as err:
            raise ConfigError(f"report.out: cannot create {out}: {err.strerror or err}") from None


# ---------------------------------------------------------------------------------- output
def _out_dir(cfg: ReportConfig) -> Path:
    return Path(cfg.out) if cfg.out else stamped_dir(runs_root() / "reports")


def selection_text(opts: Options) -> dict[str, str]:
    cfg = opts.report
    threshold = "" if cfg.threshold is None else f"{cfg.threshold:g}"
    return {"report.experiment": ",".join(cfg.experiment or []) or "(all)", "report.sweep": cfg.sweep or "",
            "report.filter": cfg.filter or "", "report.threshold": threshold}


def write(out: Path, runs: pd.DataFrame, metrics: pd.DataFrame, summary: pd.DataFrame, opts: Options,
          warnings: list[str] = ()) -> list[Path]:
    """The figures and the two summary files into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, draw in FIGURES.items():
        fig = draw(runs, metrics)
        fig.savefig(out / name, dpi=110, metadata={"Software": None})   # no version in the bytes
        written.append(out / name)
    summary.to_csv(out / "summary.csv", index=False)
    head = [f"# dpnlab report ({len(runs)} runs, {len(summary)} groups)", ""]
    head += [f"- {k}: `{v}`" for k, v in selection_text(opts).items() if v]
    if notes(runs):
        head.append(f"- preset: {notes(runs)}")
    head += [f"- warning: {w}" for w in warnings]
    head += ["- only FINISHED runs are averaged (`seeds`, one run per seed); the others are counted in "
             "running/failed/killed/diverged/duplicate",
             "- groups: task, n_dof, algo, init, η and `variant` (every config param that differs inside one)",
             "- final values: at `iterations`, the last iteration every seed of the group reached (`samples` "
             "there); `train_auc`: mean train reward over iterations 1..`iterations`; `outcome`: the task's "
             "measure (final value; n/a/NaN where not logged), `success`: share of successful episodes",
             "- intervals: 95 % percentile bootstrap of the mean over seeds", ""]
    table = summary.to_markdown(index=False, floatfmt=".4g") if len(summary) else "(no groups)"
    (out / "summary.md").write_text("\n".join(head) + "\n" + table + "\n")
    written += [out / "summary.csv", out / "summary.md"]
    return written


def log_report(opts: Options, out: Path, n_runs: int) -> str:
    """A run of its own in the experiment ``reports`` holding every file of ``out``."""
    tracker = Tracker(opts.uri, REPORTS, opts.artifacts)
    params = selection_text(opts) | {"runs": str(n_runs), "out": str(out.resolve())}
    run_id = tracker.start(f"report-{out.name}", params, {"dpnlab.kind": "report", "git_commit": git_commit(),
                                                           "out_dir": str(out.resolve())})
    try:
        tracker.log_artifact(out)
    except Exception:
        tracker.finish("FAILED")
        raise
    tracker.finish("FINISHED")
    return run_id


def _print_summary(summary: pd.DataFrame) -> None:
    """A short terminal table (the full one is summary.md): one line per group."""
    import pandas as pd

    pm = lambda m, sd: "" if pd.isna(m) else f"{m:+.4g}" + ("" if pd.isna(sd) else f" ± {sd:.2g}")
    rows = []
    for r in summary.to_dict("records"):
        dof = "" if pd.isna(r["n_dof"]) else f" {r['n_dof']}-DOF"
        init = "+demo" if r["init"] == "demo" else ""
        others = ", ".join(f"{r[s]} {s}" for s in ("running", "failed", "killed", "diverged", "duplicate") if r[s])
        variant = f" [{r['variant']}]" if r.get("variant") else ""
        rows.append({"group": f"{r['task']}{dof} {r['algo']}{init}{variant} η={r['eta']:g}", "seeds": r["seeds"],
                     "train": pm(r["final_train_mean"], r["final_train_std"]),
                     "eval": pm(r["final_eval_mean"], r["final_eval_std"]),
                     "bellman": "" if pd.isna(r["bellman_mean"]) else r["bellman_mean"],
                     "outcome": "n/a" if pd.isna(r["outcome_train_mean"])
                     else f"{r['outcome']} {r['outcome_train_mean']:.3g}",
                     "success": "n/a" if pd.isna(r["success_train_mean"]) else f"{r['success_train_mean']:.2f}",
                     "to threshold": "" if pd.isna(r["samples_to_threshold"]) else int(r["samples_to_threshold"]),
                     "not finished": others})
    cols = ["group", "seeds", "train", "eval", "bellman", "outcome", "success", "to threshold", "not finished"]
    console.console.print(console.table(f"report: final rewards over finished seeds ({len(rows)} groups)",
                                        rows, cols))


def collect(opts: Options, dedupe_keys: list[str] | None = None) -> tuple[Any, pd.DataFrame, pd.DataFrame, list[str]]:
    """Store, selection, the two tables, grouped (:func:`prepare`): (client, runs, metrics,
    warnings). Every problem of the user's input is a ConfigError, raised before anything is
    written."""
    opts.uri = opts.uri or default_uri()
    client = _client(opts.uri)
    selected = select(client, opts)
    if not selected:
        raise ConfigError(f"no runs selected ({', '.join(f'{k}={v}' for k, v in selection_text(opts).items() if v)}"
                          f" in {opts.uri})")
    runs, metrics = load(client, selected)
    runs, warnings = prepare(runs, opts.report.by or [], dedupe_keys)
    return client, runs, metrics, warnings


def warn(warnings: list[str]) -> None:
    for w in warnings:
        print(f"dpnlab: warning: {w}", file=sys.stderr)


def main(argv: list[str]) -> int:
    try:
        opts = parse_args(argv)
        if opts.report.out:
            check_out(Path(opts.report.out))
        client, runs, metrics, warnings = collect(opts)
    except ConfigError as err:
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    warn(warnings)
    summary = summarize(runs, metrics, opts.report.threshold)
    out = _out_dir(opts.report)
    write(out, runs, metrics, summary, opts, warnings)
    archive.write(out, client, runs)
    try:
        run_id = log_report(opts, out, len(runs))
    except ConfigError as err:   # a read-only store: the report is written, it is not logged
        print(f"dpnlab: warning: report not logged to the store: {err}", file=sys.stderr)
        run_id = None
    _print_summary(summary)
    logged = f"MLflow run {run_id} in experiment '{REPORTS}'" if run_id else "not logged to the store"
    console.console.print(f"report: {out}\n{logged} at {opts.uri}")
    return 0
