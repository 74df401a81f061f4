"""Which reading of Algorithm 1 is stable at Table 1's U=80: the table and the stated rule.

Why a module of its own: Algorithm 1 can be read two ways (UpdatePNetwork after each of the M
episodes, the text's; or N target updates per iteration, Table 1's: ``learn.update_every``), the
DPP family ran away under the first at U=80, and which reading the presets use must be decided
on stability, by a rule written down before the verdicts are read — never on which reading
reproduces the paper's claims. So the rule is code (:func:`choice`), its inputs are the
committed archives, and the results page prints the table and the outcome; nobody edits either.

The rule (:data:`RULE`), over the DPP family's runs (DPN and DDPN) at U=80 in the two presets
that run the two readings (:data:`READINGS`):

1. Decided only when each reading has :data:`NEED` ended seeds (finished or diverged; a stopped
   run is neither) of each of DPN and DDPN: the paper's 5 under the per-iteration reading; 3
   under the per-episode one, which costs 5× as much fitting (≈ 100 min a seed on one core of
   the 2-core CPU kind) and had 4 and 3 ended when the rule was written. Before that the
   outcome says what is missing.
2. The reading with the smaller share of diverged runs is chosen.
3. If equal: the one with the lower median *late growth* (below); if still equal, the text's
   (per episode).

*Growth* of one run (:func:`growth`): the geometric mean, over consecutive target updates, of
the ratio of max(|min P|, |max P|) on D from one to the next (``update/out_min``,
``update/out_max``: :mod:`dpnlab.diagnostics`). DPP's own fall of the preferences grows that
size linearly, so the ratio falls towards 1 as a stable run goes on; a runaway grows by
1.1–1.3 per target update. *Late growth* is taken over the second half of a run's target
updates, so the first updates (from |P| ≈ 0) do not dominate. Runs logged before the
per-target-update diagnostics existed have none: their growth is "n/a" and only their ending
counts.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from dpnlab.reporting.aggregate import PER_UPDATE

#: preset -> the reading of Algorithm 1 its DPP lines run (conf/experiment/*.yaml)
READINGS = {"fig5_u80_5dof": "episode", "fig5_u80_iteration": "iteration"}
#: the presets whose runs the table shows: the two readings and the same-schedule control
PRESETS = ("fig5_u80_5dof", "fig5_u80_iteration", "fig5_u80_control")
FAMILY = ("dpn", "ddpn")
NEED = {"episode": 3, "iteration": 5}   # ended seeds a DPP line needs, per reading (docstring)
U = 80
TEXTS = {"episode": "per episode (the text's)", "iteration": "per iteration (Table 1's N)"}
RULE = (f"Fixed before the verdicts under the per-iteration reading were read. Over DPN and DDPN at U={U}: decided "
        f"once each line has {NEED['iteration']} ended seeds (finished or diverged) per iteration and "
        f"{NEED['episode']} "
        "per episode (5x the fitting: about 100 min a seed on one core here); the reading with the smaller share of "
        "diverged runs is chosen; if equal, the one with the lower median late growth of max |P| per target update; "
        "if still equal, the text's (per episode).")


def growth(updates: pd.DataFrame) -> float:
    """Geometric mean of the ratio of max |P| between consecutive target updates (NaN below
    two). ``updates``: one row per target update, columns ``out_min`` and ``out_max``."""
    size = updates[["out_min", "out_max"]].abs().max(axis=1, skipna=True).dropna()
    if len(size) < 2 or not size.iloc[0] > 0:
        return math.nan
    return float((size.iloc[-1] / size.iloc[0]) ** (1.0 / (len(size) - 1)))


def late_growth(updates: pd.DataFrame) -> float:
    """:func:`growth` over the second half of the run's target updates."""
    return growth(updates.iloc[len(updates) // 2:])


def updates_of(metrics: pd.DataFrame, run_id: str) -> pd.DataFrame:
    """One run's per-target-update series (columns without the ``update/`` prefix), by step."""
    m = metrics[(metrics["run_id"] == run_id) & metrics["key"].astype(str).str.startswith(PER_UPDATE)]
    if not len(m):
        return pd.DataFrame(columns=["out_min", "out_max", "loss_last"])
    m = m.drop_duplicates(["key", "step"], keep="last").assign(key=m["key"].str.removeprefix(PER_UPDATE))
    return m.pivot(index="step", columns="key", values="value").sort_index()


def _reading(row: dict) -> str:
    every = row.get("params.learn.update_every")
    return "step" if every == "step" else str(every or READINGS.get(str(row.get("experiment")), "?"))


def table(runs: pd.DataFrame, metrics: pd.DataFrame) -> pd.DataFrame:
    """One row per (reading, algo) of the runs at U=80: runs, finished, diverged, stopped, the
    median late growth and last max |P| over the runs that logged them, the largest last-epoch loss."""
    rows = []
    if "params.learn.epochs" in runs:
        runs = runs[pd.to_numeric(runs["params.learn.epochs"], errors="coerce") == U]
    else:
        runs = runs.iloc[0:0]
    for r in runs.to_dict("records"):
        upd = updates_of(metrics, r["run_id"])
        size = upd[["out_min", "out_max"]].abs().max(axis=1).dropna() if {"out_min", "out_max"} <= set(upd) else []
        loss = upd["loss_last"].dropna() if "loss_last" in upd else pd.Series(dtype=float)
        rows.append({"reading": _reading(r), "algo": r["algo"], "state": r["state"],
                     "late_growth": late_growth(upd) if len(size) else math.nan,
                     "last_size": float(size.iloc[-1]) if len(size) else math.nan,
                     "max_loss": float(loss.max()) if len(loss) else math.nan, "updates": len(upd)})
    if not rows:
        return pd.DataFrame(columns=["reading", "algo", "runs", "finished", "diverged", "stopped", "late_growth",
                                     "last_size", "max_loss"])
    per_run = pd.DataFrame(rows)
    med = lambda col: float(np.nanmedian(col)) if col.notna().any() else math.nan
    out = []
    for (reading, algo), g in per_run.groupby(["reading", "algo"], sort=True):
        out.append({"reading": reading, "algo": algo, "runs": len(g), "finished": int((g["state"] == "finished").sum()),
                    "diverged": int((g["state"] == "diverged").sum()),
                    "stopped": int((~g["state"].isin(["finished", "diverged"])).sum()),
                    "late_growth": med(g["late_growth"]), "last_size": med(g["last_size"]),
                    "max_loss": float(g["max_loss"].max()) if g["max_loss"].notna().any() else math.nan})
    return pd.DataFrame(out)


def chosen(t: pd.DataFrame) -> str | None:
    """The reading :data:`RULE` picks (``episode`` or ``iteration``), None while not decided."""
    text = choice(t)
    return next((r for r, name in TEXTS.items() if text.startswith(name)), None)


def choice(t: pd.DataFrame) -> str:
    """The outcome of :data:`RULE` on :func:`table`'s rows: the chosen reading, or what is missing."""
    fam = t[t["algo"].isin(FAMILY)]
    missing = []
    for reading in READINGS.values():
        for algo in FAMILY:
            row = fam[(fam["reading"] == reading) & (fam["algo"] == algo)]
            ended = int(row["finished"].sum() + row["diverged"].sum())
            if ended < NEED[reading]:
                missing.append(f"{algo} per {reading} {ended} of {NEED[reading]}")
    if missing:
        return "not decided: ended seeds " + ", ".join(missing)
    share = {}
    for reading in READINGS.values():
        rows = fam[fam["reading"] == reading]
        share[reading] = rows["diverged"].sum() / (rows["finished"].sum() + rows["diverged"].sum())
    a, b = READINGS.values()
    if share[a] != share[b]:
        won = min(share, key=share.get)
        return f"{TEXTS[won]}: diverged {share[a]:.0%} per {a} vs {share[b]:.0%} per {b}"
    late = {r: float(np.nanmedian(fam.loc[fam["reading"] == r, "late_growth"])) for r in (a, b)}
    if not any(math.isnan(v) for v in late.values()) and late[a] != late[b]:
        won = min(late, key=late.get)
        return f"{TEXTS[won]}: diverged shares equal, median late growth {late[a]:.3f} vs {late[b]:.3f}"
    return f"{TEXTS['episode']}: diverged shares and growth equal (the text's reading)"
