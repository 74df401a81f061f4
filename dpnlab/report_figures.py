"""Aggregation over seeds and the report's figures, from two plain tables (never from MLflow).

``runs``: one row per MLflow run with the columns of :data:`GROUP`, ``run_id``, ``state``
(finished | running | failed | killed | diverged) and ``note``; ``metrics``: the long table
of metric histories (``run_id, key, step, value``). :mod:`dpnlab.report` builds both from the
store; tests build them by hand. Only FINISHED runs are averaged; the others are counted
(:func:`summarize`) and marked (divergent runs on ``eta.png``), never averaged in.

Intervals are percentile bootstrap 95 % intervals of the mean over seeds
(:func:`scipy.stats.bootstrap`, fixed generator so a report is reproducible). rliable's
stratified bootstrap was the first choice, but it pins ``arch < 8`` and arch 7 fails to
import with pandas 3 (``deprecate_kwarg``), so it does not install cleanly here.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from scipy import stats

GROUP = ["task", "n_dof", "algo", "init", "eta"]      # one summary row / one line per group
PANEL = ["task", "n_dof"]                             # one panel per task / DOF
TRAIN, EVAL, BELLMAN, DEMO = "train/avg_reward", "eval/avg_reward", "bellman_error", "demo/avg_reward"
REFERENCE_ALGOS = ("random",)                         # drawn as levels, not as learners
BELLMAN_ITERATIONS = 15                               # Fig. 7 and the summary's bellman_mean
STATES = ("running", "failed", "killed", "diverged")  # counted in the summary


# ---------------------------------------------------------------------------------- statistics
def interval(values: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean; NaN with fewer than two values."""
    values = np.asarray(values, dtype=float)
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


def history(metrics: pd.DataFrame, key: str, run_ids) -> pd.DataFrame:
    """One metric of some runs, one value per (run, step): the last logged one wins."""
    m = metrics[(metrics["key"] == key) & metrics["run_id"].isin(list(run_ids))]
    return m.drop_duplicates(["run_id", "step"], keep="last").sort_values(["run_id", "step"])


def final_values(metrics: pd.DataFrame, key: str, run_ids) -> pd.Series:
    """Each run's value at its last logged step (run_id -> value)."""
    return history(metrics, key, run_ids).groupby("run_id")["value"].last()


def seed_curve(metrics: pd.DataFrame, key: str, run_ids, by_iteration: bool = False) -> pd.DataFrame:
    """Mean and 95 % interval over runs at each step (or iteration index 1, 2, ... of each run)."""
    h = history(metrics, key, run_ids).copy()
    if by_iteration:
        h["step"] = h.groupby("run_id").cumcount() + 1
    rows = []
    for step, vals in h.groupby("step")["value"]:
        lo, hi = interval(vals.to_numpy())
        rows.append({"step": step, "mean": float(vals.mean()), "lo": lo, "hi": hi, "n": len(vals)})
    return pd.DataFrame(rows, columns=["step", "mean", "lo", "hi", "n"])


def groups(runs: pd.DataFrame, keys: list[str] = GROUP):
    """``groupby`` that keeps NaN keys (cloth tasks have no n_dof), in sorted order."""
    return runs.groupby(keys, dropna=False, sort=True)


def summarize(runs: pd.DataFrame, metrics: pd.DataFrame, threshold: float | None = None) -> pd.DataFrame:
    """One row per group: seeds averaged, final rewards (mean, ddof=1 std, interval), mean
    Bellman error over the first 15 iterations, samples to ``threshold``, and run counts."""
    rows = []
    for key, g in groups(runs):
        done = finished(g)["run_id"]
        row = dict(zip(GROUP, key if isinstance(key, tuple) else (key,)))
        row["seeds"] = len(done)
        for name, metric in (("train", TRAIN), ("eval", EVAL)):
            final = final_values(metrics, metric, done)
            row[f"final_{name}_mean"] = float(final.mean()) if len(final) else math.nan
            row[f"final_{name}_std"] = float(final.std(ddof=1)) if len(final) > 1 else math.nan
            row[f"final_{name}_ci_low"], row[f"final_{name}_ci_high"] = interval(final.to_numpy())
        be = history(metrics, BELLMAN, done).groupby("run_id").head(BELLMAN_ITERATIONS)
        per_run = be.groupby("run_id")["value"].mean()
        row["bellman_mean"] = float(per_run.mean()) if len(per_run) else math.nan
        row["samples_to_threshold"] = math.nan
        if threshold is not None and len(done):
            curve = seed_curve(metrics, TRAIN, done)
            reached = curve[curve["mean"] >= threshold]
            if len(reached):
                row["samples_to_threshold"] = float(reached["step"].iloc[0])
        row["runs"] = len(g)
        for state in STATES:
            row[state] = int((g["state"] == state).sum())
        rows.append(row)
    out = pd.DataFrame(rows)
    if len(out):
        out["n_dof"] = out["n_dof"].astype("Int64")
    return out


# ---------------------------------------------------------------------------------- drawing
def _panels(runs: pd.DataFrame) -> list[tuple]:
    return [k for k, _ in groups(runs, PANEL)]


def _in_panel(runs: pd.DataFrame, panel: tuple) -> pd.DataFrame:
    task, n_dof = panel
    same_dof = runs["n_dof"].isna() if pd.isna(n_dof) else runs["n_dof"] == n_dof
    return runs[(runs["task"] == task) & same_dof]


def panel_title(panel: tuple) -> str:
    task, n_dof = panel
    return str(task) if pd.isna(n_dof) else f"{task} {int(n_dof)}-DOF"


def _lines(runs: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """(label, runs) per algorithm × init of one panel, × η where that pair has several."""
    out = []
    for (algo, init), g in groups(runs, ["algo", "init"]):
        label = f"{algo}+demo" if init == "demo" else str(algo)
        etas = sorted(g["eta"].dropna().unique())
        if len(etas) > 1:
            out += [(f"{label} η={eta:g}", g[g["eta"] == eta]) for eta in etas]
        else:
            out.append((label, g))
    return out


def notes(runs: pd.DataFrame) -> str:
    """The presets' ``note`` (what a *_cpu preset scales down), for a figure's caption."""
    col = runs["note"] if "note" in runs else pd.Series(dtype=object)
    found = [str(n) for n in col.dropna().unique() if str(n).strip() and str(n) != "None"]
    return "; ".join(found)


def _figure(title: str, runs: pd.DataFrame, nrows: int, ncols: int) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(max(4.2 * ncols, 6.0) + 0.6, 3.2 * nrows + 1.0), layout="constrained")
    fig.suptitle(title)
    caption = notes(runs)
    if caption:
        fig.supxlabel(caption, fontsize=8, wrap=True)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _empty(title: str, runs: pd.DataFrame, why: str) -> Figure:
    fig, axes = _figure(title, runs, 1, 1)
    axes[0, 0].text(0.5, 0.5, why, ha="center", va="center", transform=axes[0, 0].transAxes)
    axes[0, 0].set_axis_off()
    return fig


COLOURS = {"ddpn": "tab:red", "dpn": "tab:orange", "dueling_dqn": "tab:blue", "dqn": "tab:green",
           "dqn_episode": "tab:olive", "dueling_dqn_episode": "tab:cyan", "supervised": "tab:purple",
           "random": "tab:gray"}


def _style(label: str, index: int = 0) -> dict:
    """One colour per algorithm (the same in every panel and figure), solid with demos and
    dashed without: the pairs a reader compares (Figs. 5, 9, 11) sit side by side."""
    import zlib

    import matplotlib
    head = label.split(" (n=")[0]
    name, _, eta = head.partition(" η=")
    algo = name.replace("+demo", "")
    if eta:   # lines per η (Fig. 6 layout): colour by log η, line style by algorithm
        shade = min(max((math.log10(float(eta)) + 2.0) / 5.0, 0.0), 1.0)   # η 0.01 .. 1000
        styles = ("-", "--", ":", "-.")
        return {"color": matplotlib.colormaps["viridis"](shade),
                "linestyle": styles[zlib.crc32(name.encode()) % len(styles)]}
    if " [" in algo:   # report.by variants of one algorithm: one colour per line, in order
        return {"color": matplotlib.colormaps["tab10"].colors[index % 10],
                "linestyle": "-" if "+demo" in name else "--"}
    spare = list(matplotlib.colormaps["tab20"].colors)
    colour = COLOURS.get(algo, spare[zlib.crc32(algo.encode()) % len(spare)])
    return {"color": colour, "linestyle": "-" if "+demo" in name else "--"}


def _band(ax, curve: pd.DataFrame, label: str, index: int = 0) -> None:
    (line,) = ax.plot(curve["step"], curve["mean"], marker=".", label=label, **_style(label, index))
    if curve["lo"].notna().any():
        ax.fill_between(curve["step"], curve["lo"], curve["hi"], alpha=0.2, color=line.get_color())


def reference_levels(runs: pd.DataFrame, metrics: pd.DataFrame) -> dict[str, float]:
    """Demo level (mean ``demo/avg_reward`` of init=demo runs) and random level (mean final
    train reward of finished algo=random runs) of one panel, where they exist."""
    levels = {}
    demo = history(metrics, DEMO, runs.loc[runs["init"] == "demo", "run_id"])
    if len(demo):
        levels["demo level"] = float(demo["value"].mean())
    rand = final_values(metrics, TRAIN, finished(runs[runs["algo"].isin(REFERENCE_ALGOS)])["run_id"])
    if len(rand):
        levels["random level"] = float(rand.mean())
    return levels


def draw_curves(runs: pd.DataFrame, metrics: pd.DataFrame) -> Figure:
    """``curves.png``: train (top row) and greedy eval (bottom row) reward against samples,
    mean and 95 % interval over finished seeds, one column per task / DOF, one line per
    algorithm × init, demo and random levels as dashed reference lines (Figs. 5, 9, 11)."""
    title = "learning curves (mean step reward; band: 95 % bootstrap interval over seeds)"
    panels = _panels(runs)
    if not panels:
        return _empty(title, runs, "no runs")
    fig, axes = _figure(title, runs, 2, len(panels))
    for col, panel in enumerate(panels):
        here = _in_panel(runs, panel)
        levels = reference_levels(here, metrics)
        learners = finished(here[~here["algo"].isin(REFERENCE_ALGOS)])
        for row, (metric, what) in enumerate(((TRAIN, "train"), (EVAL, "greedy eval"))):
            ax = axes[row, col]
            for k, (label, g) in enumerate(_lines(learners)):
                curve = seed_curve(metrics, metric, g["run_id"])
                if len(curve):
                    _band(ax, curve, f"{label} (n={g['run_id'].nunique()})", k)
            for (name, level), style in zip(levels.items(), ("--", ":")):
                ax.axhline(level, linestyle=style, color="black" if name.startswith("demo") else "grey",
                           label=name)
            ax.set_title(f"{panel_title(panel)} — {what}", fontsize=10)
            ax.set_xlabel("samples")
            ax.set_ylabel(metric)
            if ax.get_lines():
                ax.legend(fontsize=7)
            else:
                ax.text(0.5, 0.5, "no finished runs", ha="center", va="center", transform=ax.transAxes)
    return fig


def draw_eta(runs: pd.DataFrame, metrics: pd.DataFrame) -> Figure:
    """``eta.png``: final train reward against η (log axis) per algorithm × init, mean and
    95 % interval over finished seeds; each divergent run a red × at its η on the axis
    bottom (Fig. 6)."""
    title = "final train reward against η (× = diverged run)"
    runs = runs[~runs["algo"].isin(REFERENCE_ALGOS) & (runs["eta"] > 0)]
    panels = _panels(runs)
    if not panels:
        return _empty(title, runs, "no runs with an η")
    fig, axes = _figure(title, runs, 1, len(panels))
    for col, panel in enumerate(panels):
        ax, here = axes[0, col], _in_panel(runs, panel)
        for (algo, init), g in groups(finished(here), ["algo", "init"]):
            final = final_values(metrics, TRAIN, g["run_id"]).rename("value").to_frame()
            final = final.join(g.set_index("run_id")["eta"])
            pts = [(eta, v.mean(), *interval(v.to_numpy())) for eta, v in final.groupby("eta")["value"]]
            if pts:
                etas, means, lo, hi = map(np.array, zip(*pts))
                label = f"{algo}+demo" if init == "demo" else str(algo)
                (line,) = ax.plot(etas, means, marker="o", label=label, **_style(label))
                ax.fill_between(etas, lo, hi, alpha=0.2, color=line.get_color())
        div = here[here["state"] == "diverged"]
        if len(div):
            ax.plot(div["eta"], np.full(len(div), 0.03), linestyle="none", marker="x", color="red",
                    markersize=9, transform=ax.get_xaxis_transform(), label=f"diverged ({len(div)})")
        ax.set_xscale("log")
        ax.set_title(panel_title(panel), fontsize=10)
        ax.set_xlabel("η")
        ax.set_ylabel(f"final {TRAIN}")
        if ax.get_lines():
            ax.legend(fontsize=7)
    return fig


def draw_bellman(runs: pd.DataFrame, metrics: pd.DataFrame) -> Figure:
    """``bellman.png``: Bellman error per iteration (1..15), mean and 95 % interval over
    finished seeds, one line per algorithm × init (× η where several) (Fig. 7)."""
    title = "Bellman error per iteration (Eq. 18), mean over seeds"
    runs = runs[~runs["algo"].isin(REFERENCE_ALGOS)]
    have = set(metrics.loc[metrics["key"] == BELLMAN, "run_id"])
    runs = runs[runs["run_id"].isin(have)]
    panels = _panels(finished(runs))
    if not panels:
        return _empty(title, runs, "no finished run logged bellman_error")
    fig, axes = _figure(title, runs, 1, len(panels))
    for col, panel in enumerate(panels):
        ax = axes[0, col]
        for k, (label, g) in enumerate(_lines(finished(_in_panel(runs, panel)))):
            curve = seed_curve(metrics, BELLMAN, g["run_id"], by_iteration=True)
            curve = curve[curve["step"] <= BELLMAN_ITERATIONS]
            if len(curve):
                _band(ax, curve, label, k)
        ax.set_title(panel_title(panel), fontsize=10)
        ax.set_xlabel("iteration")
        ax.set_ylabel(BELLMAN)
        ax.legend(fontsize=7)
    return fig


FIGURES = {"curves.png": draw_curves, "eta.png": draw_eta, "bellman.png": draw_bellman}
