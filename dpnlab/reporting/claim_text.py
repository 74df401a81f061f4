"""A line of the claims' summary as the verdicts show it: its name, its per-seed values, and the
text of the numbers, the pairs and the statistics beside that a verdict rests on.

Why apart from :mod:`dpnlab.reporting.claim_rules`: the rules decide a verdict, this module only
reads a summary row and writes it out; the results page names lines with the same
:func:`label`, and how a number is written can change without a rule in sight. The note of a
line's diverged runs stays with the rules: it says "unstable", a rule's judgement
(:func:`dpnlab.reporting.claim_rules.unstable`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from dpnlab.reporting.verdict_stats import Difference, mean_interval

SHOWN = {"final_train": "final", "last_train": "last", "train_auc": "auc"}   # per-seed means shown beside
# beside a Bellman-error claim: the other forms of Eq. 18 (fixed set raw and normalised, on D)
SHOWN_BELLMAN = {"bellman_fixed_norm": "fixed set/|V|", "bellman_fixed": "fixed set raw", "bellman": "on D"}
BESIDE = ("final_eval", "outcome_train", "success_train")                    # summary means, never judged on


def label(r, with_u: bool = False) -> str:
    """A summary row's line name (``algo``, ``+demo``, ``η=`` off the paper's 1); with ``with_u``
    its U too, unless the line learns per env step (no U)."""
    name = f"{r['algo']}+demo" if r["init"] == "demo" else str(r["algo"])
    eta = r.get("eta")
    name = name if eta is None or pd.isna(eta) or eta == 1.0 else f"{name} η={eta:g}"
    u = r.get("epochs")
    if with_u and not r.get("per_step") and u is not None and not pd.isna(u):
        name = f"{name} U={u:g}"
    return name


def num_text(v, fmt: str = "+.3f") -> str:
    return "n/a" if v is None or pd.isna(v) else format(float(v), fmt)


def diverged_flags(r) -> np.ndarray:
    flags = r.get("seed_diverged")
    return np.asarray(flags if isinstance(flags, tuple) else (), dtype=bool)


def values(r, stat: str, scored: bool = True) -> np.ndarray:
    """A line's per-seed values of ``stat`` (finite ones): every ended seed, or (``scored=False``)
    the finished ones alone."""
    v = r.get(f"{stat}_values")
    v = np.asarray(v if isinstance(v, tuple) else (), dtype=float)
    if not scored:
        v = v[~diverged_flags(r)]
    return v[np.isfinite(v)]


def seeds_text(r, with_u: bool = False) -> str:
    """"ddpn 2 of 3": finished seeds of the ended ones (finished + diverged)."""
    flags = diverged_flags(r)
    return f"{label(r, with_u)} {len(flags) - int(flags.sum())} of {len(flags)}"


def line_text(r, stat: str, with_u: bool = False) -> str:
    """"ddpn -0.706 [-0.81, -0.60] (-0.712, -0.700, -0.805†)": the mean over scored seeds, its
    t interval and the seeds' values in seed order († diverged, scored by its last finite values)."""
    v = r.get(f"{stat}_values")
    v = v if isinstance(v, tuple) else ()
    seeds = ", ".join(num_text(x) + ("†" if d else "") for x, d in zip(v, diverged_flags(r)))
    fin = values(r, stat)
    lo, hi = mean_interval(fin)
    ci = "" if pd.isna(lo) else f" [{num_text(lo)}, {num_text(hi)}]"
    return f"{label(r, with_u)} {num_text(fin.mean() if len(fin) else np.nan)}{ci} ({seeds or 'no seed'})"


def lines_text(rows: pd.DataFrame, stat: str, with_u: bool = False) -> str:
    return "; ".join(line_text(r, stat, with_u) for _, r in rows.iterrows())


def beside_text(rows: pd.DataFrame, stat: str, with_u: bool = False) -> str:
    """Per line, the other per-seed statistics' means and the summary's eval and outcomes."""
    out = []
    for _, r in rows.iterrows():
        parts = [f"{name} {num_text(values(r, s).mean() if len(values(r, s)) else np.nan, '.3g')}"
                 for s, name in (SHOWN_BELLMAN if stat.startswith("bellman") else SHOWN).items() if s != stat]
        for s in BESIDE:
            name = {"final_eval": "eval", "outcome_train": f"train {r.get('outcome', 'outcome')}",
                    "success_train": "train success"}[s]
            parts.append(f"{name} {num_text(r.get(f'{s}_mean'), '.3g')}")
        out.append(f"{label(r, with_u)}: {', '.join(parts)}")
    return "; ".join(out)


# ---------------------------------------------------------------------------------- pairs
@dataclass(frozen=True)
class Pair:
    x: str
    y: str
    d: Difference
    rel: str          # above, below, level, too few seeds, not measured
    where: str = ""   # "U=3" in a scan


def p_text(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def pair_text(p: Pair) -> str:
    d = p.d
    ci = "" if pd.isna(d.lo) else f" [{num_text(d.lo)}, {num_text(d.hi)}]"
    test = "" if pd.isna(d.p_holm) else f", p {p_text(d.p)}, Holm {p_text(d.p_holm)}"
    return f"{p.x} − {p.y} {num_text(d.diff)}{ci}, P(A>B) {num_text(d.poi, '.2f')}{test}: {p.rel}"
