"""The report's figures, from the two plain tables of :mod:`dpnlab.reporting.aggregate` (never from MLflow).

Only FINISHED runs are drawn (averaged over seeds, aligned on the iteration index); divergent
runs are marked on ``eta.png``. A curve's point that averages fewer seeds than its line has
(a seed resumed for more iterations, a metric some iteration did not log) is drawn as a hollow
circle, and the line's label says how many such points it has. Where any run logged the
task's outcome measure (``train/final_distance``, ``train/flipped``, ``train/fold_stage`` and
their ``eval/`` twins), ``curves.png`` has two more rows for it, beside the reward.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from dpnlab.reporting.aggregate import (
    BELLMAN,
    BELLMAN_ITERATIONS,
    DEMO,
    EVAL,
    TASK_OUTCOME,
    TRAIN,
    bellman_means,
    final_values,
    finished,
    groups,
    history,
    interval,
    per_step,
    seed_curve,
    with_iterations,
    without_u,
)

PANEL = ["task", "n_dof"]                             # one panel per task / DOF
REFERENCE_ALGOS = ("random",)                         # drawn as levels, not as learners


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


def line_label(algo, init, variant="") -> str:
    """A line's name: ``algo``, ``+demo`` with demonstrations, `` [variant]`` where the group has one."""
    label = f"{algo}+demo" if init == "demo" else str(algo)
    return f"{label} [{variant}]" if isinstance(variant, str) and variant else label


def _lines(runs: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """(label, runs) per algorithm × init × variant of one panel, × η where that has several."""
    if "variant" not in runs.columns:
        runs = runs.assign(variant="")
    out = []
    for (algo, init, variant), g in groups(runs, ["algo", "init", "variant"]):
        label = line_label(algo, init, variant)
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
    """Mean line, 95 % band, and a hollow circle on each point that averages fewer seeds than
    the line has (the label counts them)."""
    partial = curve[~curve["full"].astype(bool)] if "full" in curve else curve.iloc[:0]
    if len(partial):
        label = f"{label}, {len(partial)} point(s) with fewer seeds: ○"
    (line,) = ax.plot(curve["step"], curve["mean"], marker=".", label=label, **_style(label, index))
    if curve["lo"].notna().any():
        ax.fill_between(curve["step"], curve["lo"], curve["hi"], alpha=0.2, color=line.get_color())
    if len(partial):
        ax.scatter(partial["step"], partial["mean"], s=40, facecolors="none", edgecolors=line.get_color(), zorder=3)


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


def outcome_rows(runs: pd.DataFrame, metrics: pd.DataFrame) -> list[tuple[str, str]]:
    """The rows ``curves.png`` adds for the outcome measures: ("train"/"eval", measure) for each
    measure of the selection's tasks (:data:`TASK_OUTCOME`) that some run logged."""
    logged = set(metrics["key"].unique()) if len(metrics) else set()
    measures = sorted({TASK_OUTCOME[t] for t in runs["task"].dropna().unique() if t in TASK_OUTCOME})
    return [(side, m) for m in measures for side in ("train", "eval") if f"{side}/{m}" in logged]


def draw_curves(runs: pd.DataFrame, metrics: pd.DataFrame) -> Figure:
    """``curves.png``: train (top row) and greedy eval (second row) reward against samples,
    mean and 95 % interval over finished seeds aligned on the iteration, one column per task /
    DOF, one line per algorithm × init (× variant), demo and random levels as dashed reference
    lines (Figs. 5, 9, 11); below them a row per logged outcome measure (train, eval) of the
    tasks (reacher final distance, handkerchief flipped share, t-shirt fold stage)."""
    title = "learning curves (mean step reward; band: 95 % bootstrap interval over seeds)"
    panels = _panels(runs)
    if not panels:
        return _empty(title, runs, "no runs")
    metrics = with_iterations(metrics)
    extra = outcome_rows(runs, metrics)
    rows = [(TRAIN, "train", True), (EVAL, "greedy eval", True)]
    rows += [(f"{side}/{m}", f"{'train' if side == 'train' else 'greedy eval'} {m}", False) for side, m in extra]
    fig, axes = _figure(title, runs, len(rows), len(panels))
    for col, panel in enumerate(panels):
        here = _in_panel(runs, panel)
        levels = reference_levels(here, metrics)
        learners = finished(here[~here["algo"].isin(REFERENCE_ALGOS)])
        for row, (metric, what, reward) in enumerate(rows):
            ax = axes[row, col]
            wanted = reward or metric.split("/", 1)[1] == TASK_OUTCOME.get(panel[0])
            for k, (label, g) in enumerate(_lines(learners) if wanted else []):
                curve = seed_curve(metrics, metric, g["run_id"])
                if len(curve):
                    _band(ax, curve, f"{label} (n={g['run_id'].nunique()})", k)
            for (name, level), style in zip(levels.items() if reward else (), ("--", ":")):
                ax.axhline(level, linestyle=style, color="black" if name.startswith("demo") else "grey",
                           label=name)
            ax.set_title(f"{panel_title(panel)} — {what}", fontsize=10)
            ax.set_xlabel("samples")
            ax.set_ylabel(metric)
            if ax.get_lines():
                ax.legend(fontsize=7)
            else:
                why = "no finished runs" if reward or wanted else "not this task's measure"
                why = "not logged" if wanted and not reward and len(learners) else why
                ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes)
    return fig


def draw_eta(runs: pd.DataFrame, metrics: pd.DataFrame) -> Figure:
    """``eta.png``: final train reward against η (log axis) per algorithm × init, mean and
    95 % interval over finished seeds; each divergent run a red × at its η on the axis
    bottom (Fig. 6)."""
    title = "final train reward against η (× = diverged run)"
    metrics = with_iterations(metrics)
    runs = runs[~runs["algo"].isin(REFERENCE_ALGOS) & (runs["eta"] > 0)]
    panels = _panels(runs)
    if not panels:
        return _empty(title, runs, "no runs with an η")
    fig, axes = _figure(title, runs, 1, len(panels))
    for col, panel in enumerate(panels):
        ax, here = axes[0, col], _in_panel(runs, panel)
        done = finished(here)
        done = done if "variant" in done.columns else done.assign(variant="")
        for (algo, init, variant), g in groups(done, ["algo", "init", "variant"]):
            pts = []
            for eta, ge in g.groupby("eta"):   # final values per η: each η's own common last iteration
                v = final_values(metrics, TRAIN, ge["run_id"])
                if len(v):
                    pts.append((eta, v.mean(), *interval(v.to_numpy())))
            if pts:
                etas, means, lo, hi = map(np.array, zip(*pts))
                label = line_label(algo, init, variant)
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
    finished seeds, one line per algorithm × init (× η where several) (Fig. 7). Iterations are
    numbered by the run's iteration index, so one that logged no Bellman error keeps its place."""
    title = "Bellman error per iteration (Eq. 18), mean over seeds"
    metrics = with_iterations(metrics)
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
            curve = seed_curve(metrics, BELLMAN, g["run_id"], by_iteration=True)   # by iteration index
            curve = curve[curve["step"] <= BELLMAN_ITERATIONS]
            if len(curve):
                _band(ax, curve, label, k)
        ax.set_title(panel_title(panel), fontsize=10)
        ax.set_xlabel("iteration")
        ax.set_ylabel(BELLMAN)
        ax.legend(fontsize=7)
    return fig


def _level(ax, values: pd.Series, label: str) -> None:
    """A line that does not depend on the x axis: its mean across the axes, its interval a band."""
    lo, hi = interval(values.to_numpy())
    line = ax.axhline(float(values.mean()), label=label, **_style(label))
    if not math.isnan(lo):
        ax.axhspan(lo, hi, alpha=0.12, color=line.get_color())


def draw_epochs(runs: pd.DataFrame, metrics: pd.DataFrame) -> Figure:
    """``epochs.png``, the U scan: the final train reward (top, Fig. 5's statistic) and
    the mean Bellman error over iterations 1-15 (bottom, Fig. 7's) against U, the epochs per
    target update (log axis), one line per algorithm × init × η × the rest of the variant, mean
    and 95 % interval over finished seeds at each U. A line learning per env step (classic DQN:
    U unused) is one level across the axis, its seeds counted once whatever U its runs logged.
    Panels where no line has runs at two U or more are left out."""
    title = "the U scan: final train reward and Bellman error against U"
    metrics = with_iterations(metrics)
    runs = finished(runs[~runs["algo"].isin(REFERENCE_ALGOS)])
    u_col = runs["params.learn.epochs"] if "params.learn.epochs" in runs else pd.Series(np.nan, index=runs.index)
    variant = runs["variant"] if "variant" in runs else pd.Series("", index=runs.index)
    runs = runs.assign(u=pd.to_numeric(u_col, errors="coerce"), scan=variant.map(without_u))
    key = ["algo", "init", "eta", "scan"]
    scanned = [p for p in _panels(runs) if any(not per_step(g) and g["u"].nunique() > 1
                                               for _, g in groups(_in_panel(runs, p), key))]
    if not scanned:
        return _empty(title, runs, "no line has finished runs at two U or more")
    stats = ((f"final {TRAIN}", lambda ids: final_values(metrics, TRAIN, ids)),
             (f"{BELLMAN}, mean of iterations 1-{BELLMAN_ITERATIONS}", lambda ids: bellman_means(metrics, ids)))
    fig, axes = _figure(title, runs, len(stats), len(scanned))
    for col, panel in enumerate(scanned):
        for (algo, init, eta, scan), g in groups(_in_panel(runs, panel), key):
            label = line_label(algo, init, scan) + ("" if eta == 1.0 else f" η={eta:g}")
            for row, (_, values_of) in enumerate(stats):
                ax = axes[row, col]
                if per_step(g):   # the same runs may be logged at several U (one per preset): one seed once
                    values = values_of(g.drop_duplicates("seed", keep="last")["run_id"])
                    if len(values):
                        _level(ax, values, f"{label}, per env step: no U (n={len(values)})")
                    continue
                pts = [(u, v.mean(), *interval(v.to_numpy()), len(v))
                       for u, gu in g.groupby("u") for v in [values_of(gu["run_id"])] if len(v)]
                if pts:
                    us, means, lo, hi, n = map(np.array, zip(*pts))
                    seeds = "/".join(str(k) for k in n)
                    (line,) = ax.plot(us, means, marker="o", label=f"{label} (n={seeds})", **_style(label))
                    ax.fill_between(us, lo, hi, alpha=0.2, color=line.get_color())
        for row, (what, _) in enumerate(stats):
            ax = axes[row, col]
            ax.set_xscale("log")
            ticks = sorted(runs.loc[~runs["u"].isna(), "u"].unique())
            ax.set_xticks(ticks, [f"{u:g}" for u in ticks])
            ax.minorticks_off()   # the log axis' own minor labels (4×10^0 …) would overlap the U ticks
            ax.set_title(panel_title(panel), fontsize=10)
            ax.set_xlabel("U (epochs per target update)")
            ax.set_ylabel(what)
            if ax.get_lines():
                ax.legend(fontsize=7)
    return fig


def _abs_max(m: pd.DataFrame) -> pd.DataFrame:
    """max(|min|, |max|) of P (or Q) on D per target update, from the signed extremes logged."""
    lo = m[m["key"] == "update/out_min"].set_index("step")["value"]
    hi = m[m["key"] == "update/out_max"].set_index("step")["value"]
    both = pd.concat([lo.abs(), hi.abs()], axis=1).max(axis=1).sort_index()
    return pd.DataFrame({"step": both.index, "value": both.to_numpy()})


UPDATE_ROWS = (("max |P| or |Q| on D", _abs_max),
               ("loss, last epoch", lambda m: m[m["key"] == "update/loss_last"].sort_values("step")),
               ("Eq. 18 on the fixed set / mean |V|",
                lambda m: m[m["key"] == "update/bellman_error_fixed_norm"].sort_values("step")))


def draw_updates(runs: pd.DataFrame, metrics: pd.DataFrame) -> Figure:
    """``updates.png``: the runaway diagnostics per target update (:mod:`dpnlab.diagnostics`), one
    thin line per seed, finished and diverged alike (a diverging seed is what this figure is for,
    drawn dotted), one colour per line: the size of the fitted values, the fit's loss and Eq. 18
    on the fixed evaluation set, on log axes against the target update's index."""
    title = "per target update θ⁻ ← θ, one line per seed"
    runs = runs[~runs["algo"].isin(REFERENCE_ALGOS) & runs["state"].isin(("finished", "diverged"))]
    runs = runs[runs["run_id"].isin(set(metrics.loc[metrics["key"] == "update/out_max", "run_id"]))]
    panels = _panels(runs)
    if not panels:
        return _empty(title, runs, "no finished or diverged run logged the per-target-update diagnostics")
    fig, axes = _figure(title, runs, len(UPDATE_ROWS), len(panels))
    for col, panel in enumerate(panels):
        for k, (label, g) in enumerate(_lines(_in_panel(runs, panel))):
            style = _style(label, k)
            for j, (rid, state) in enumerate(zip(g["run_id"], g["state"])):
                m = metrics[metrics["run_id"] == rid]
                for row, (_, series_of) in enumerate(UPDATE_ROWS):
                    h = series_of(m)
                    axes[row, col].plot(h["step"], h["value"].abs(), lw=0.9, alpha=0.8, color=style["color"],
                                        linestyle=":" if state == "diverged" else "-",
                                        label=f"{label} (n={len(g)})" if j == 0 and row == 0 else None)
        for row, (what, _) in enumerate(UPDATE_ROWS):
            ax = axes[row, col]
            ax.set_yscale("log")
            ax.set_title(panel_title(panel), fontsize=10)
            ax.set_xlabel("target update θ⁻ ← θ")
            ax.set_ylabel(what)
        if axes[0, col].get_lines():
            axes[0, col].legend(fontsize=7)
    return fig


FIGURES = {"curves.png": draw_curves, "eta.png": draw_eta, "bellman.png": draw_bellman, "epochs.png": draw_epochs,
           "updates.png": draw_updates}
