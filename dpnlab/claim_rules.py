"""The rules that give a claim of :mod:`dpnlab.claims` its verdict, and the claim's shape.

Each rule is a pure function of one *context* of the report's summary DataFrame
(:func:`dpnlab.report_data.summarize`: one row per line, with ``<stat>_mean/_ci_low/_ci_high``
and ``seeds``) and a :class:`Claim`; it returns a :class:`Result`, or ``None`` when the context
holds no pair it can judge. Kept apart from the table of claims so that the paper's claims read
as data and the rules are tested on hand-made summaries (``tests/test_claims.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd

Line = tuple[str, str]                                 # (algo, init); "*" matches any
CONTEXT = ("experiment", "task", "n_dof", "variant")   # one budget of one experiment
LARGE_ETA = 10.0                                       # "very large η" (the paper's grid ends at 20)
ETA_RANGE = (0.01, 0.3)                                # "in a suitable range, i.e. [0.01, 0.3]"
STATS = {"final_train": "train/avg_reward, final (at the common last iteration)",
         "train_auc": "train/avg_reward, mean over iterations (area under the learning curve)",
         "bellman": "bellman_error, mean over iterations 1-15"}
BESIDE = ("final_train", "final_eval", "outcome_train", "success_train")   # shown, never judged on

RULES_TEXT = {
    "compare": "A vs B on the claim's statistic, per pair of lines (a in A, b in B): **above** when a's 95 % "
               "interval lies wholly above b's (a.ci_low > b.ci_high), **below** when wholly below, **level** when "
               "they overlap; **too few seeds** when a line has fewer than 2 finished seeds (no interval); "
               "**diverged** when a line has no finished seed and diverged runs. One verdict for the claim when "
               "every pair agrees, else **mixed** (the pairs listed). Lines at the task's paper η (1) only. A claim "
               "on both halves of a split (Fig. 9: with and without demos) also gets a **not measured** row for each "
               "half an experiment with a verdict lacks, naming the missing line.",
    "dof_trend": "gap(n) = mean of A's final means − mean of B's final means at n DOF, per budget "
                 "(U, samples) across experiments; **grows** when the gap rises at every step to more DOF, "
                 "**shrinks** when it falls at every step, **mixed** otherwise; **not measured** with fewer "
                 "than 2 DOF values holding both A and B.",
    "eta_trend": f"per algorithm, the η values in [{ETA_RANGE[0]}, {ETA_RANGE[1]}] with finished seeds, their "
                 "mean train reward over iterations (learning speed): **increasing** when it rises at every step "
                 "to a larger η, **decreasing** when it falls at every step, **mixed** otherwise; **not "
                 "measured** with fewer than 2 such η.",
    "by_u": "the `compare` rule at each U (epochs per target update) where A has lines at two U or more, "
            "across experiments of one task, DOF, sample budget and otherwise equal config; B's lines at the "
            "same U, and B's per-env-step lines (learn.epochs unused) at every U; of two rows of one line at "
            "one U the one with more seeds. A pair of lines is decided at a U when its relation there is "
            "above, below or level; its undecided pairs (too few seeds, diverged, not measured) are left out "
            "of that U and named. **<v> at every U** when every pair of lines has one relation at every U "
            "where it is decided (v: that relation, or **mixed** when the pairs differ), **changes with U** "
            "when a pair has two, **too few seeds** when no pair is decided at 2 U or more (the undecided "
            "U are listed in the note).",
    "diverges": f"per algorithm, share of diverged runs at the largest η ≥ {LARGE_ETA:g} in the store against the "
                "share at η ≤ 1: **diverged** when the large-η share is above 0 and above the η ≤ 1 share, **no "
                f"divergence** otherwise; **not measured** without a run at η ≥ {LARGE_ETA:g}.",
}


@dataclass(frozen=True)
class Claim:
    id: str
    figure: str
    text: str
    task: str
    a: tuple[Line, ...]
    b: tuple[Line, ...] | None        # None: every other line of the context; (): none (trend rules)
    stat: str                         # a key of STATS: the summary columns <stat>_mean/_ci_low/_ci_high
    rule: str                         # a key of RULES
    expect: str                       # the verdict that means the paper's claim holds
    context: tuple[str, ...] = CONTEXT
    eta: float | None = 1.0           # compare lines at this η (None: every η)
    split: tuple[str, tuple[str, ...]] | None = None   # a context key and the values the claim speaks of


# ---------------------------------------------------------------------------------- helpers
def _matches(row, line: Line) -> bool:
    return line[0] in ("*", row["algo"]) and line[1] in ("*", row["init"])


def pick(rows: pd.DataFrame, lines: tuple[Line, ...] | None, exclude: pd.DataFrame | None = None) -> pd.DataFrame:
    if lines is None:
        return rows[~rows.index.isin(exclude.index)] if exclude is not None else rows
    return rows[[any(_matches(r, ln) for ln in lines) for _, r in rows.iterrows()]]


def sides(rows: pd.DataFrame, claim: Claim) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The claim's ``a`` and ``b`` lines among ``rows``, at the claim's η (``b=None``: every other line)."""
    if claim.eta is not None:
        rows = rows[rows["eta"] == claim.eta]
    a = pick(rows, claim.a)
    return a, pick(rows, claim.b, exclude=a)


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


def _num(v, fmt: str = "+.3f") -> str:
    return "n/a" if v is None or pd.isna(v) else format(float(v), fmt)


def stat_text(r, stat: str, with_u: bool = False) -> str:
    ci = "" if pd.isna(r.get(f"{stat}_ci_low")) else f" [{_num(r[f'{stat}_ci_low'])}, {_num(r[f'{stat}_ci_high'])}]"
    return f"{label(r, with_u)} {_num(r.get(f'{stat}_mean'))}{ci}"


def beside_text(rows: pd.DataFrame, stat: str, with_u: bool = False) -> str:
    out = []
    for _, r in rows.iterrows():
        parts = []
        for s in BESIDE:
            if s == stat:
                continue
            name = {"final_train": "train", "final_eval": "eval",
                    "outcome_train": f"train {r.get('outcome', 'outcome')}", "success_train": "train success"}[s]
            parts.append(f"{name} {_num(r.get(f'{s}_mean'), '.3g')}")
        out.append(f"{label(r, with_u)}: {', '.join(parts)}")
    return "; ".join(out)


def _diverged_note(rows: pd.DataFrame) -> str:
    """The note "ddpn: 1 of 2 runs diverged", counted over the runs that have ended: a run still
    going has not diverged yet, so it is named apart ("(1 still running)") rather than counted."""
    def one(r) -> str:
        going = int(r.get("running", 0))
        return (f"{label(r)}: {int(r['diverged'])} of {int(r['runs']) - going} runs diverged"
                + (f" ({going} still running)" if going else ""))
    return "; ".join(one(r) for _, r in rows.iterrows() if r.get("diverged", 0))


def relation(a, b, stat: str) -> str:
    """The pairwise rule (see RULES_TEXT['compare']) on two summary rows."""
    for r in (a, b):
        if r["seeds"] == 0 and r.get("diverged", 0):
            return "diverged"
    if a["seeds"] < 2 or b["seeds"] < 2:
        return "too few seeds"
    alo, ahi, blo, bhi = (a[f"{stat}_ci_low"], a[f"{stat}_ci_high"], b[f"{stat}_ci_low"], b[f"{stat}_ci_high"])
    if any(pd.isna(v) for v in (alo, ahi, blo, bhi)):
        return "not measured"
    if alo > bhi:
        return "above"
    if ahi < blo:
        return "below"
    return "level"


def _pair_text(pairs, sep: str = ", ") -> str:
    """(a line, b line, relation) triples as "ddpn above dqn, dpn level dqn"."""
    return sep.join(f"{x} {rel} {y}" for x, y, rel in pairs)


@dataclass
class Result:
    verdict: str
    numbers: str = ""
    beside: str = ""
    note: str = ""
    used: pd.DataFrame | None = None


# ---------------------------------------------------------------------------------- rules
def rule_compare(rows: pd.DataFrame, claim: Claim) -> Result | None:
    a, b = sides(rows, claim)
    if not len(a) or not len(b):
        return None
    pairs = {(label(ra), label(rb)): relation(ra, rb, claim.stat) for _, ra in a.iterrows() for _, rb in b.iterrows()}
    found = set(pairs.values())
    verdict = found.pop() if len(found) == 1 else "mixed"
    used = pd.concat([a, b])
    note = [] if verdict != "mixed" else [_pair_text(((x, y, v) for (x, y), v in pairs.items()), "; ")]
    note += [n for n in (_diverged_note(used),) if n]
    return Result(verdict, "; ".join(stat_text(r, claim.stat) for _, r in used.iterrows()),
                  beside_text(used, claim.stat), " | ".join(note), used)


def _one_per_line(rows: pd.DataFrame) -> pd.DataFrame:
    """Of several rows of one line (one config run in two experiments), the one with most seeds."""
    return rows.sort_values("seeds", ascending=False, kind="stable").drop_duplicates(["algo", "init", "eta"])


DECIDED = ("above", "below", "level")   # a pair's relation that says something; the rest are undecided


def rule_by_u(rows: pd.DataFrame, claim: Claim) -> Result | None:
    """:func:`rule_compare` at each U of a scan (see RULES_TEXT['by_u']).

    The scan's question is whether a pair of lines keeps its relation from one U to another, so it
    is answered pair by pair, on the U where that pair is decided: a line with one finished seed at
    one U leaves its own pairs out there, it does not make the whole U "mixed" (which would read
    as a change with U that no two numbers show)."""
    a_all, b_all = sides(rows, claim)
    us = sorted({float(u) for u in a_all["epochs"].dropna()}) if len(a_all) else []
    if len(us) < 2 or not len(b_all):
        return None
    free_mask = b_all["per_step"].fillna(False).astype(bool) if "per_step" in b_all else pd.Series(False, b_all.index)
    free = _one_per_line(b_all[free_mask])
    cells, used = [], [free]
    for u in us:
        a = _one_per_line(a_all[a_all["epochs"] == u])
        b_u = _one_per_line(b_all[~free_mask & (b_all["epochs"] == u)])
        b = pd.concat([b_u, free])
        if not len(a) or not len(b):
            continue
        pairs = tuple((label(ra), label(rb), relation(ra, rb, claim.stat)) for _, ra in a.iterrows()
                      for _, rb in b.iterrows())
        known = tuple(p for p in pairs if p[2] in DECIDED)
        left = tuple(p for p in pairs if p[2] not in DECIDED)
        found = {rel for *_, rel in (known or pairs)}
        cells.append((u, found.pop() if len(found) == 1 else "mixed", known, left, pd.concat([a, b_u])))
        used += [a, b_u]
    if len(cells) < 2:
        return None
    seen: dict[tuple[str, str], list[str]] = {}   # a pair of lines -> its relation at each U it is decided
    for _, _, known, _, _ in cells:
        for x, y, rel in known:
            seen.setdefault((x, y), []).append(rel)
    if not seen or max(map(len, seen.values())) < 2:
        verdict = "too few seeds"
    elif any(len(set(rels)) > 1 for rels in seen.values()):
        verdict = "changes with U"
    else:
        rels = {rel for rels in seen.values() for rel in rels}
        verdict = f"{rels.pop() if len(rels) == 1 else 'mixed'} at every U"

    def cell_text(v: str, known: tuple, left: tuple) -> str:
        text = "mixed: " + _pair_text(known) if v == "mixed" and known else v
        return text + (f"; left out: {_pair_text(left)}" if known and left else "")
    stats = lambda g: "; ".join(stat_text(r, claim.stat, True) for _, r in g.iterrows())
    numbers = [f"U={u:g}: {cell_text(v, known, left)} ({stats(g)})" for u, v, known, left, g in cells]
    if len(free):
        numbers.append(f"per env step, every U: {'; '.join(stat_text(r, claim.stat) for _, r in free.iterrows())}")
    all_used = pd.concat(used)
    note = [f"U={u:g} {v}, left out" for u, v, known, _, _ in cells if not known]
    note += [f"U={u:g} pairs left out: {_pair_text(left)}" for u, _, known, left, _ in cells if known and left]
    note += [n for n in (_diverged_note(all_used),) if n]
    return Result(verdict, "; ".join(numbers), beside_text(all_used, claim.stat, True), " | ".join(note), all_used)


def _steps(values: list[float]) -> str:
    ups = [y > x for x, y in zip(values, values[1:])]
    downs = [y < x for x, y in zip(values, values[1:])]
    return "rises" if all(ups) else "falls" if all(downs) else "mixed"


def rule_dof_trend(rows: pd.DataFrame, claim: Claim) -> Result | None:
    rows = rows[rows["eta"] == claim.eta] if claim.eta is not None else rows
    gaps, used = [], []
    for n_dof, g in rows.groupby("n_dof", sort=True):
        a, b = pick(g, claim.a), pick(g, claim.b)
        ma, mb = a[f"{claim.stat}_mean"].dropna(), b[f"{claim.stat}_mean"].dropna()
        if len(ma) and len(mb):
            exps = ", ".join(sorted(set(g["experiment"].astype(str)))) if "experiment" in g else ""
            gaps.append((int(n_dof), float(ma.mean() - mb.mean()), exps))
            used.append(pd.concat([a, b]))
    if not used:
        return None
    numbers = "; ".join(f"{n} DOF: gap {_num(v)} ({e})" for n, v, e in gaps)
    if len(gaps) < 2:
        return Result("not measured", numbers, note="one DOF only", used=pd.concat(used))
    trend = _steps([v for _, v, _ in gaps])
    verdict = {"rises": "grows", "falls": "shrinks"}.get(trend, "mixed")
    all_used = pd.concat(used)
    return Result(verdict, numbers, beside_text(all_used, claim.stat), _diverged_note(all_used), all_used)


def rule_eta_trend(rows: pd.DataFrame, claim: Claim) -> Result | None:
    a = pick(rows, claim.a)
    if a["eta"].nunique() < 2:   # a context of one η is no η experiment
        return None
    inside = a[(a["eta"] >= ETA_RANGE[0]) & (a["eta"] <= ETA_RANGE[1]) & (a["seeds"] > 0)].sort_values("eta")
    numbers = "; ".join(f"η={r['eta']:g}: {_num(r[f'{claim.stat}_mean'])} ({int(r['seeds'])} seeds)"
                        for _, r in inside.iterrows())
    if len(inside) < 2:
        return Result("not measured", numbers, note=f"fewer than 2 η in [{ETA_RANGE[0]}, {ETA_RANGE[1]}]", used=a)
    trend = _steps(inside[f"{claim.stat}_mean"].tolist())
    verdict = {"rises": "increasing", "falls": "decreasing"}.get(trend, "mixed")
    return Result(verdict, numbers, beside_text(inside, claim.stat), _diverged_note(inside), inside)


def rule_diverges(rows: pd.DataFrame, claim: Claim) -> Result | None:
    a = pick(rows, claim.a)
    if a["eta"].nunique() < 2:
        return None
    share = lambda g: (int(g["diverged"].sum()), int(g["runs"].sum()))
    large = a[a["eta"] >= LARGE_ETA]
    small = a[a["eta"] <= 1.0]
    ds, ns = share(small)
    if not len(large):
        return Result("not measured", f"η ≤ 1: {ds}/{ns} diverged", note=f"no run at η ≥ {LARGE_ETA:g}", used=a)
    top = large[large["eta"] == large["eta"].max()]
    dl, nl = share(top)
    verdict = "diverged" if dl > 0 and dl / nl > (ds / ns if ns else 0.0) else "no divergence"
    numbers = f"η={top['eta'].iloc[0]:g}: {dl}/{nl} diverged; η ≤ 1: {ds}/{ns} diverged"
    return Result(verdict, numbers, beside_text(top, claim.stat), "", pd.concat([top, small]))


RULES: dict[str, Callable[[pd.DataFrame, Claim], Result | None]] = {
    "compare": rule_compare, "dof_trend": rule_dof_trend, "eta_trend": rule_eta_trend, "diverges": rule_diverges,
    "by_u": rule_by_u}
