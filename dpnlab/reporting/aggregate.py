"""The report's data: runs grouped, seeds aggregated, from two plain tables (never from MLflow).

``runs``: one row per MLflow run (``run_id``, ``state``, the columns of :data:`BASE`, ``seed``,
``note``, ``params.<key>``, optionally ``end_time``); ``metrics``: the long table of metric
histories (``run_id, key, step, value``). :mod:`dpnlab.commands.report` builds both from the store;
tests build them by hand. :func:`prepare` groups and dedupes the runs, :func:`summarize` makes
one row per group; :mod:`dpnlab.reporting.plots` and :mod:`dpnlab.reporting.claims` read the result.

- **Groups** (:func:`prepare`): task, n_dof, algo, init, η, and ``variant``: every config
  param whose value differs between runs of one (task, n_dof, algo, init, η) — budgets
  (``iterations``, ``learn.epochs``), any ``learn.*``, task parameters — joins the group key
  of every run, so runs of different budgets are never averaged together (a warning names the
  keys). Params that do not change what is computed are left out (:data:`NOT_CONFIG`).
- **Seeds**: one run per (group, seed): of several FINISHED runs of one seed the latest is
  kept, the others get the state ``duplicate`` (counted, never averaged; a warning says so).
- **Iterations**: a run's iteration index is the rank of a step among the steps the run logged
  any per-iteration metric at (every iteration logs ``train/avg_reward``), so curves of runs
  whose samples per iteration differ (cloth episodes cut short) align on the iteration, and an
  iteration that logged no Bellman error keeps its number.
- **Final values**: each run's value at the group's common last iteration (the last one every
  finished seed reached), so a seed resumed for more iterations does not move the budget.

Intervals are percentile bootstrap 95 % intervals of the mean over seeds
(:func:`scipy.stats.bootstrap`, fixed generator so a report is reproducible). rliable's
stratified bootstrap was the first choice, but it pins ``arch < 8`` and arch 7 fails to
import with pandas 3 (``deprecate_kwarg``), so it does not install cleanly here.

- **Seed scores** (:func:`claim_summary`, what ``dpnlab claims`` judges on): per line, one value
  per seed that ended (finished or diverged) of each of :data:`SEED_STATS`. "Final" is the mean
  of the last :data:`FINAL_K` iterations, because one iteration is 5 exploring episodes; the
  area under the curve is taken over samples. A diverged seed is scored, not dropped: its curve
  is held at its last finite value up to the line's last iteration, and a seed with no finite
  value at all takes the line's worst value, so a line does not look better for losing seeds.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy import stats

BASE = ["task", "n_dof", "algo", "init", "eta"]
GROUP = [*BASE, "variant"]                            # one summary row / one line per group
TRAIN, EVAL, BELLMAN, DEMO = "train/avg_reward", "eval/avg_reward", "bellman_error", "demo/avg_reward"
# the outcomes the paper reports: a run may lack any of them (NaN, never an error)
OUTCOME_KEYS = ("final_reward", "success", "final_distance", "flipped", "fold_stage")
TASK_OUTCOME = {"reacher": "final_distance", "handkerchief": "flipped", "tshirt": "fold_stage"}
OUTCOME_METRICS = tuple(f"{side}/{k}" for k in OUTCOME_KEYS for side in ("train", "eval"))
# Eq. 18 on the task's fixed evaluation set (dpnlab.eval_set): the same transitions for every learner
BELLMAN_FIXED, BELLMAN_FIXED_NORM = "bellman_error_fixed", "bellman_error_fixed_norm"
# per target update (dpnlab.diagnostics), drawn by the report's updates.png
PER_UPDATE = "update/"   # dpnlab.diagnostics.PREFIX: steps are target update indices
UPDATE_KEYS = ("update/out_min", "update/out_max", "update/loss_last", "update/bellman_error_fixed_norm")
METRIC_KEYS = (TRAIN, EVAL, BELLMAN, BELLMAN_FIXED, BELLMAN_FIXED_NORM, DEMO, *OUTCOME_METRICS,
               *UPDATE_KEYS)   # what dpnlab.commands.report loads
BELLMAN_ITERATIONS = 15                               # Fig. 7 and the summary's bellman_mean
FINAL_K = 3             # "final": mean of the last 3 iterations (reacher: 450 samples around the paper's ≈ 2000)
SEED_STATS = {          # the claims' per-seed statistics -> whether a higher value is better
    "final_train": True, "last_train": True, "train_auc": True, "bellman": False, "bellman_fixed": False,
    "bellman_fixed_norm": False}
# the Bellman-error statistics: the mean over iterations 1..BELLMAN_ITERATIONS of each metric
BELLMAN_STATS = {"bellman": BELLMAN, "bellman_fixed": BELLMAN_FIXED, "bellman_fixed_norm": BELLMAN_FIXED_NORM}
STATES = ("running", "failed", "killed", "diverged", "duplicate")   # counted in the summary
# params that say where or how fast a run ran, not what it computed: never a group key
NOT_CONFIG = ("seed", "seeds", "threads", "device", "resume", "note", "keep_checkpoints", "learn.stack",
              "learn.parallel_seeds", "task.experiment")
NOT_CONFIG_PREFIXES = ("tracking.", "report.", "demo.")


# ---------------------------------------------------------------------------------- statistics
def interval(values, seed: int = 0) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean; NaN with fewer than two values."""
    values = np.sort(np.asarray(values, dtype=float))   # the seeds' order (MLflow's random run ids) never matters
    values = values[np.isfinite(values)]
    if len(values) < 2:
        return math.nan, math.nan
    if np.all(values == values[0]):
        return float(values[0]), float(values[0])
    ci = stats.bootstrap((values,), np.mean, n_resamples=2000, method="percentile",
                         rng=np.random.default_rng(seed)).confidence_interval
    return float(ci.low), float(ci.high)


def finished(runs: pd.DataFrame) -> pd.DataFrame:
    return runs[runs["state"] == "finished"]


def with_iterations(metrics: pd.DataFrame) -> pd.DataFrame:
    """``metrics`` with an ``iteration`` column (1, 2, ...): the rank of the step among the
    positive steps at which the run logged any per-iteration metric (``demo/`` and ``init/``
    values at step 0 have none: NaN; nor do the per-target-update ``update/`` series, whose
    step is the target update's index, not samples)."""
    if "iteration" in metrics.columns:
        return metrics
    m = metrics.copy()
    per_target_update = m["key"].astype(str).str.startswith(PER_UPDATE)
    per_iter = (m["step"] > 0) & ~m["key"].astype(str).str.startswith(("demo/", "init/")) & ~per_target_update
    grid = m.loc[per_iter, ["run_id", "step"]].drop_duplicates()
    grid["iteration"] = grid.groupby("run_id")["step"].rank(method="dense").astype(int)
    out = m.merge(grid, on=["run_id", "step"], how="left")
    out.loc[per_target_update.to_numpy(), "iteration"] = np.nan
    return out


def history(metrics: pd.DataFrame, key: str, run_ids) -> pd.DataFrame:
    """One metric of some runs, one value per (run, step): the last logged one wins."""
    m = with_iterations(metrics)
    m = m[(m["key"] == key) & m["run_id"].isin(list(run_ids))]
    return m.drop_duplicates(["run_id", "step"], keep="last").sort_values(["run_id", "step"])


def common_last(h: pd.DataFrame) -> float:
    """The last iteration that every run of ``h`` (one metric's history) reached."""
    return float(h.groupby("run_id")["iteration"].max().min()) if len(h) else math.nan


def final_values(metrics: pd.DataFrame, key: str, run_ids, at: float | None = None) -> pd.Series:
    """Each run's value at iteration ``at`` (default: the runs' common last iteration), or at its
    last iteration before it where that one logged none (run_id -> value)."""
    h = history(metrics, key, run_ids)
    at = common_last(h) if at is None else at
    return h[h["iteration"] <= at].groupby("run_id")["value"].last()


def seed_curve(metrics: pd.DataFrame, key: str, run_ids, by_iteration: bool = False) -> pd.DataFrame:
    """Mean and 95 % interval over runs per iteration index; ``step`` is the mean samples at
    that iteration (or the iteration itself with ``by_iteration``); ``n`` the runs averaged and
    ``full`` whether that is every run given that logged ``key``."""
    h = history(metrics, key, run_ids)
    total = h["run_id"].nunique()
    rows = []
    for it, g in h.groupby("iteration"):
        vals = g["value"].to_numpy()
        lo, hi = interval(vals)
        rows.append({"iteration": int(it), "step": int(it) if by_iteration else float(g["step"].mean()),
                     "mean": float(vals.mean()), "lo": lo, "hi": hi, "n": len(vals), "full": len(vals) == total})
    return pd.DataFrame(rows, columns=["iteration", "step", "mean", "lo", "hi", "n", "full"])


def bellman_means(metrics: pd.DataFrame, run_ids) -> pd.Series:
    """Each run's mean Bellman error over iterations 1..15 (Fig. 7's window; run_id -> value)."""
    be = history(metrics, BELLMAN, run_ids)
    return be[be["iteration"] <= BELLMAN_ITERATIONS].groupby("run_id")["value"].mean()


def per_step(g: pd.DataFrame) -> bool:
    """Whether every run of ``g`` learned on the per-env-step schedule (classic DQN,
    ``learn.update_every=step``), which never reads ``learn.epochs``: such a line is one
    baseline for every U of a U scan, whatever U its runs logged."""
    col = "params.learn.update_every"
    return col in g.columns and len(g) > 0 and bool((g[col].astype(str) == "step").all())


def without_u(variant) -> str:
    """A group's ``variant`` less its U (``learn.epochs=…``): what the cells of a U scan share."""
    return ", ".join(p for p in str(variant or "").split(", ") if p and not p.startswith("learn.epochs="))


def run_auc(metrics: pd.DataFrame, key: str, run_ids, at: float | None = None) -> pd.Series:
    """Each run's mean of ``key`` over iterations 1..``at`` (default: the common last one): the
    area under its learning curve per iteration, a measure of learning speed."""
    h = history(metrics, key, run_ids)
    at = common_last(h) if at is None else at
    return h[h["iteration"] <= at].groupby("run_id")["value"].mean()


def groups(runs: pd.DataFrame, keys: list[str] | None = None):
    """``groupby`` that keeps NaN keys (cloth tasks have no n_dof), in sorted order."""
    keys = [k for k in (keys or GROUP) if k in runs.columns]
    return runs.groupby(keys, dropna=False, sort=True)


# ---------------------------------------------------------------------------------- grouping
def _config_keys(runs: pd.DataFrame) -> list[str]:
    return sorted(c[len("params."):] for c in runs.columns if c.startswith("params.")
                  and c[len("params."):] not in NOT_CONFIG
                  and not c[len("params."):].startswith(NOT_CONFIG_PREFIXES))


def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v)) or str(v) in ("", "None", "nan")


def differing_keys(runs: pd.DataFrame) -> dict[str, list[str]]:
    """Config params with two or more (non-missing) values inside one (experiment, task, n_dof,
    algo, init, η) -> the values seen. A run that lacks a param (logged before it existed)
    differs in nothing. Per experiment: two presets that run one algorithm two ways (Algorithm
    1's two readings: ``learn.update_every`` episode | iteration) are apart by their experiment
    already, and a key that differs only between them must not relabel every other line of
    each (the per-step DQN's ``step`` would no longer share a context with the DPN lines)."""
    found: dict[str, set] = {}
    base = [k for k in ["experiment", *BASE] if k in runs.columns]
    for key in _config_keys(runs):
        col = f"params.{key}"
        for _, g in runs.groupby(base, dropna=False):
            vals = {str(v) for v in g[col] if not _missing(v)}
            if len(vals) > 1:
                found.setdefault(key, set()).update(vals)
    return {k: sorted(v) for k, v in sorted(found.items())}


def _value(v) -> str:
    return "n/a" if _missing(v) else str(v)


def prepare(runs: pd.DataFrame, by: list[str] | None = None,
            dedupe_keys: list[str] | None = None) -> tuple[pd.DataFrame, list[str]]:
    """Runs with their ``variant`` (the ``report.by`` keys, then every config param that differs
    inside a group, as ``key=value, ...``; "" when none) and superseded duplicates marked;
    returns (runs, warnings). ``by`` names params (``learn.gamma``) or ``note``; a param no run
    has is a ValueError naming it. ``dedupe_keys``: what makes two runs one measurement
    (default: the group and the seed)."""
    runs = runs.copy()
    cols: list[tuple[str, str]] = []
    for k in by or []:
        col = k if k in runs.columns and not k.startswith(("params.", "tags.")) else f"params.{k}"
        if col not in runs.columns:
            raise ValueError(f"report.by: no run of the selection has a param {k!r}")
        cols.append((k, col))
    warnings = []
    differ = differing_keys(runs)
    given = {k for k, _ in cols}
    for key in differ:
        if key not in given:
            cols.append((key, f"params.{key}"))
    if {k for k in differ if k not in given}:
        listed = "; ".join(f"{k} ({', '.join(v)})" for k, v in differ.items() if k not in given)
        warnings.append(f"runs of one algorithm × init × η differ in {listed}: kept apart as separate "
                        "groups (column `variant`), never averaged together")
    if cols:
        runs["variant"] = runs.apply(lambda r: ", ".join(str(r[c]) if k == "note" else f"{k}={_value(r[c])}"
                                                         for k, c in cols), axis=1)
    else:
        runs["variant"] = ""
    runs, dup = _dedupe(runs, dedupe_keys or [*GROUP, "seed"])
    if dup:
        warnings.append(dup)
    return runs, warnings


def _dedupe(runs: pd.DataFrame, keys: list[str]) -> tuple[pd.DataFrame, str]:
    """Of several FINISHED runs of one (group, seed), the latest (``end_time``, else the later
    row) stays finished and the others become ``duplicate``."""
    keys = [k for k in keys if k in runs.columns]
    if "seed" not in keys:
        return runs, ""
    done = runs[(runs["state"] == "finished") & runs["seed"].notna()].copy()
    done["_order"] = range(len(done))
    order = ["end_time", "_order"] if "end_time" in done.columns else ["_order"]
    done = done.sort_values(order, kind="stable", na_position="first")
    older = done[done.duplicated(keys, keep="last")]
    if not len(older):
        return runs, ""
    runs.loc[older.index, "state"] = "duplicate"
    what = sorted({f"{r['algo']}{'+demo' if r['init'] == 'demo' else ''} seed {int(r['seed'])}"
                   for _, r in older.iterrows()})
    return runs, (f"{len(older)} finished run(s) repeat a (config, seed) already in the selection "
                  f"({', '.join(what)}): the latest finished run of each is kept, the older counted as `duplicate`")


# ---------------------------------------------------------------------------------- summary
def _stat(row: dict, name: str, values: pd.Series) -> None:
    row[f"{name}_mean"] = float(values.mean()) if len(values) else math.nan
    row[f"{name}_ci_low"], row[f"{name}_ci_high"] = interval(values.to_numpy())


def _param_value(g: pd.DataFrame, key: str) -> float:
    col = f"params.{key}"
    if col not in g.columns:
        return math.nan
    vals = pd.to_numeric(g[col], errors="coerce").dropna().unique()
    return float(vals[0]) if len(vals) == 1 else math.nan


def summarize(runs: pd.DataFrame, metrics: pd.DataFrame, threshold: float | None = None,
              keys: list[str] | None = None) -> pd.DataFrame:
    """One row per group (``keys``, default :data:`GROUP`) over its finished seeds: the budget
    (``iterations`` = the common last iteration, ``samples`` at it, ``epochs`` = U, ``per_step``:
    U unused), final
    rewards (mean, ddof=1 std, interval), the mean train reward over iterations (``train_auc``),
    the mean Bellman error over iterations 1..15, the task's outcome measure and success
    (NaN where not logged), samples to ``threshold``, and run counts."""
    if "variant" not in runs.columns:
        runs = runs.assign(variant="")
    metrics = with_iterations(metrics)
    keys = [k for k in (keys or GROUP) if k in runs.columns]
    rows = []
    for key, g in groups(runs, keys):
        done = finished(g)["run_id"]
        row = dict(zip(keys, key if isinstance(key, tuple) else (key,)))
        row["seeds"] = len(done)
        h = history(metrics, TRAIN, done)
        row["iterations"] = common_last(h)
        row["iterations_max"] = float(h["iteration"].max()) if len(h) else math.nan
        at_end = h[h["iteration"] == row["iterations"]]
        row["samples"] = float(at_end["step"].mean()) if len(at_end) else math.nan
        row["epochs"] = _param_value(g, "learn.epochs")
        row["per_step"] = per_step(g)
        for name, metric in (("train", TRAIN), ("eval", EVAL)):
            final = final_values(metrics, metric, done)
            row[f"final_{name}_mean"] = float(final.mean()) if len(final) else math.nan
            row[f"final_{name}_std"] = float(final.std(ddof=1)) if len(final) > 1 else math.nan
            row[f"final_{name}_ci_low"], row[f"final_{name}_ci_high"] = interval(final.to_numpy())
        _stat(row, "train_auc", run_auc(metrics, TRAIN, done))
        _stat(row, "bellman", bellman_means(metrics, done))
        outcome = TASK_OUTCOME.get(str(row.get("task")), "")
        row["outcome"] = outcome or "n/a"
        for name, k in (("outcome", outcome), ("success", "success")):
            for side in ("train", "eval"):
                values = final_values(metrics, f"{side}/{k}", done) if k else pd.Series(dtype=float)
                _stat(row, f"{name}_{side}", values)
        row["samples_to_threshold"] = math.nan
        if threshold is not None and len(done):
            curve = seed_curve(metrics, TRAIN, done)
            reached = curve[(curve["mean"] >= threshold) & curve["full"]]
            if len(reached):
                row["samples_to_threshold"] = float(reached["step"].iloc[0])
        row["runs"] = len(g)
        for state in STATES:
            row[state] = int((g["state"] == state).sum())
        rows.append(row)
    out = pd.DataFrame(rows)
    if len(out) and "n_dof" in out:
        out["n_dof"] = out["n_dof"].astype("Int64")
    return out


# ---------------------------------------------------------------------------------- seed scores
def _held(h: pd.DataFrame, to: float, hold: bool) -> tuple[np.ndarray, np.ndarray]:
    """One run's finite (samples, values) at iterations up to ``to``; with ``hold`` (a diverged
    run) its last finite value carried on to iteration ``to``, its samples at its own pace."""
    h = h[(h["iteration"] <= to) & np.isfinite(h["value"])]
    steps, values = h["step"].to_numpy(float), h["value"].to_numpy(float)
    last = float(h["iteration"].max()) if len(h) else math.nan
    if hold and len(h) and last < to:
        more = np.arange(1, int(to - last) + 1)
        steps = np.concatenate([steps, steps[-1] + more * steps[-1] / last])
        values = np.concatenate([values, np.full(len(more), values[-1])])
    return steps, values


def _auc(steps: np.ndarray, values: np.ndarray) -> float:
    """Area under the curve over samples / the samples it spans (one point: its value)."""
    if len(values) < 2 or steps[-1] <= steps[0]:
        return float(values.mean()) if len(values) else math.nan
    return float(np.trapezoid(values, steps) / (steps[-1] - steps[0]))


def _scores(train: pd.DataFrame, bellman: dict[str, pd.DataFrame], ended: pd.DataFrame) -> dict[str, list[float]]:
    """Each ended run's :data:`SEED_STATS` (rows of ``ended`` in order) up to the line's common
    last iteration (of its finished runs; of every ended run when none finished)."""
    done = ended.loc[ended["state"] == "finished", "run_id"]
    at = common_last(train[train["run_id"].isin(done)]) if len(done) else (
        float(train["iteration"].max()) if len(train) else math.nan)
    out: dict[str, list[float]] = {k: [] for k in SEED_STATS}
    for rid, state in zip(ended["run_id"], ended["state"]):
        hold = state == "diverged"
        steps, values = _held(train[train["run_id"] == rid], at, hold)
        out["final_train"].append(float(values[-FINAL_K:].mean()) if len(values) else math.nan)
        out["last_train"].append(float(values[-1]) if len(values) else math.nan)
        out["train_auc"].append(_auc(steps, values))
        for stat, hist in bellman.items():
            _, be = _held(hist[hist["run_id"] == rid], min(BELLMAN_ITERATIONS, at), hold)
            out[stat].append(float(be.mean()) if len(be) else math.nan)
    for key, higher in SEED_STATS.items():   # a seed with nothing finite: the line's worst value
        vals = np.asarray(out[key])
        known = vals[np.isfinite(vals)]
        if len(known):
            vals[~np.isfinite(vals)] = known.min() if higher else known.max()
        out[key] = vals.tolist()
    return out


def claim_summary(runs: pd.DataFrame, metrics: pd.DataFrame, keys: list[str] | None = None) -> pd.DataFrame:
    """:func:`summarize`'s rows with the seeds' scores beside: ``seed_ids`` and ``seed_diverged``
    (one entry per ended run, by seed) and ``<stat>_values`` for each of :data:`SEED_STATS`."""
    if "variant" not in runs.columns:
        runs = runs.assign(variant="")
    metrics = with_iterations(metrics)
    out = summarize(runs, metrics, keys=keys)
    train = history(metrics, TRAIN, runs["run_id"])
    bellman = {stat: history(metrics, key, runs["run_id"]) for stat, key in BELLMAN_STATS.items()}
    extra = []
    for _, g in groups(runs, keys):
        ended = g[g["state"].isin(("finished", "diverged"))]
        ended = ended.assign(_seed=ended["seed"] if "seed" in ended else np.nan).sort_values("_seed", kind="stable")
        scores = _scores(train[train["run_id"].isin(ended["run_id"])],
                         {k: h[h["run_id"].isin(ended["run_id"])] for k, h in bellman.items()}, ended)
        extra.append({"seed_ids": tuple(ended["_seed"].tolist()),
                      "seed_diverged": tuple((ended["state"] == "diverged").tolist())}
                     | {f"{k}_values": tuple(v) for k, v in scores.items()})
    return pd.concat([out, pd.DataFrame(extra, index=out.index)], axis=1) if len(out) else out
