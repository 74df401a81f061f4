"""The rules that give a claim of :mod:`dpnlab.reporting.claims` its verdict, and the claim's shape.

Each rule is a pure function of one *context* of the claims' summary DataFrame
(:func:`dpnlab.reporting.aggregate.claim_summary`: one row per line, with each ended seed's score of
every statistic, ``<stat>_values``, and whether it diverged) and a :class:`Claim`; it returns a
:class:`Result`, or ``None`` when the context holds no pair it can judge. Kept apart from the
table of claims so that the paper's claims read as data and the rules are tested on hand-made
summaries (``tests/test_claims.py``); the statistics are :mod:`dpnlab.reporting.verdict_stats`,
the text of a line, a pair and the numbers beside them :mod:`dpnlab.reporting.claim_text`.

Every rule can say "does not hold": a verdict is one of :data:`VERDICTS`, computed twice: with
the diverged seeds scored (the verdict) and on the finished seeds alone (``survivors``, beside).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd
from scipy import stats as sps

from dpnlab.reporting.claim_text import (
    Pair,
    beside_text,
    diverged_flags,
    label,
    lines_text,
    num_text,
    p_text,
    pair_text,
    seeds_text,
    values,
)
from dpnlab.reporting.verdict_stats import ALPHA, contrast, decide, difference, holm, relation

Line = tuple[str, str]                                 # (algo, init); "*" matches any
CONTEXT = ("experiment", "task", "n_dof", "variant")   # one budget of one experiment
MIN_SEEDS = 5                                          # seeds a line needs for a decided verdict
LARGE_ETA = 10.0                                       # "very large η" (the paper's grid ends at 20)
ETA_RANGE = (0.01, 0.3)                                # "in a suitable range, i.e. [0.01, 0.3]"
HOLDS, FAILS, NOT_SHOWN, FEW, NOT_MEASURED, CHANGES = (
    "holds", "does not hold", "not shown", "too few seeds", "not measured", "changes with U")
VERDICTS = (HOLDS, FAILS, CHANGES, NOT_SHOWN, FEW, NOT_MEASURED)
OPPOSITE = {"above": "below", "below": "above"}

@dataclass(frozen=True)
class Claim:
    id: str
    figure: str
    text: str
    task: str
    a: tuple[Line, ...]
    b: tuple[Line, ...] | None        # None: every other line of the context; (): none (trend rules)
    stat: str                         # a key of claims.STATS: the summary column <stat>_values
    rule: str                         # a key of RULES
    expect: str                       # compare, by_u: "above" or "below", the paper's direction of A against B
    context: tuple[str, ...] = CONTEXT
    eta: float | None = 1.0           # compare lines at this η (None: every η)
    split: tuple[str, tuple[str, ...]] | None = None   # a context key and the values the claim speaks of
    not_b: tuple[str, ...] = ()       # algorithms never in b (b=None): a baseline that does not learn


@dataclass
class Result:
    verdict: str
    numbers: str = ""
    pairs: str = ""
    beside: str = ""
    note: str = ""
    used: pd.DataFrame | None = None
    survivors: str = ""               # the verdict on the finished seeds alone


# ---------------------------------------------------------------------------------- lines
def _matches(row, line: Line) -> bool:
    return line[0] in ("*", row["algo"]) and line[1] in ("*", row["init"])


def pick(rows: pd.DataFrame, lines: tuple[Line, ...] | None, exclude: pd.DataFrame | None = None) -> pd.DataFrame:
    if lines is None:
        return rows[~rows.index.isin(exclude.index)] if exclude is not None else rows
    return rows[[any(_matches(r, ln) for ln in lines) for _, r in rows.iterrows()]]


def sides(rows: pd.DataFrame, claim: Claim) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The claim's ``a`` and ``b`` lines among ``rows``, at the claim's η (``b=None``: every other
    line but the algorithms of ``not_b``)."""
    if claim.eta is not None:
        rows = rows[rows["eta"] == claim.eta]
    a = pick(rows, claim.a)
    b = pick(rows, claim.b, exclude=a)
    return a, b[~b["algo"].isin(claim.not_b)] if claim.not_b else b


def unstable(r) -> bool:
    flags = diverged_flags(r)
    return len(flags) >= MIN_SEEDS and 2 * int(flags.sum()) > len(flags)


def diverged_note(rows: pd.DataFrame, with_u: bool = False) -> str:
    """"ddpn: 1 of 3 runs diverged", counted over the runs that have ended: a run still going has
    not diverged yet, so it is named apart ("(1 still running)"); "unstable" past half."""
    def one(r) -> str:
        going = int(r.get("running", 0))
        flags = diverged_flags(r)
        return (f"{label(r, with_u)}: {int(flags.sum())} of {len(flags)} runs diverged"
                + (" (unstable)" if unstable(r) else "") + (f" ({going} still running)" if going else ""))
    return "; ".join(one(r) for _, r in rows.iterrows() if diverged_flags(r).any() or r.get("diverged", 0))


# ---------------------------------------------------------------------------------- pairs
def judge(pairs: list[tuple], stat: str, scored: bool = True, with_u: bool = False) -> list[Pair]:
    """``pairs``: (a row, b row[, where]); each pair's difference, the testable ones (both lines
    with :data:`MIN_SEEDS` values) decided together (:func:`dpnlab.reporting.verdict_stats.decide`)."""
    diffs, tested, status = [], [], []
    for ra, rb, *_ in pairs:
        a, b = values(ra, stat, scored), values(rb, stat, scored)
        diffs.append(difference(a, b))
        ok = len(a) >= MIN_SEEDS and len(b) >= MIN_SEEDS
        tested.append(ok)
        status.append("" if ok else NOT_MEASURED if not len(a) or not len(b) else FEW)
    return [Pair(label(p[0], with_u), label(p[1], with_u), d, d.relation or s, p[2] if len(p) > 2 else "")
            for p, d, s in zip(pairs, decide(diffs, tested), status)]


def outcome(rels: list[str], expect: str, shaky: bool = False) -> str:
    """A claim's verdict from its pairs' relations (see RULES_TEXT['compare'])."""
    if shaky or OPPOSITE[expect] in rels:
        return FAILS
    if NOT_MEASURED in rels:
        return NOT_MEASURED
    if FEW in rels:
        return FEW
    return HOLDS if rels and all(r == expect for r in rels) else NOT_SHOWN


def _why(verdict: str, checked: list[Pair], shaky: list[str], expect: str, rows: pd.DataFrame, stat: str,
         with_u: bool = False) -> str:
    """The note that says what a verdict rests on: the pairs against the claim, its unstable
    lines, or the lines with too few seeds."""
    if verdict in (FAILS, CHANGES):
        against = [f"{p.x} {p.rel} {p.y}" + (f" at {p.where}" if p.where else "") for p in checked
                   if p.rel == OPPOSITE[expect]]
        return "; ".join([*(f"{x} unstable: the claim needs it {expect}" for x in shaky), *against])
    if verdict == NOT_MEASURED:
        return "no value of the statistic: " + ", ".join(label(r, with_u) for _, r in rows.iterrows()
                                                        if not len(values(r, stat)))
    few = [seeds_text(r, with_u) for _, r in rows.iterrows() if 0 < len(values(r, stat)) < MIN_SEEDS]
    return f"fewer than {MIN_SEEDS} seeds: {', '.join(few)}" if verdict == FEW and few else ""


# ---------------------------------------------------------------------------------- rules
def rule_compare(rows: pd.DataFrame, claim: Claim) -> Result | None:
    a, b = sides(rows, claim)
    if not len(a) or not len(b):
        return None
    pairs = [(ra, rb) for _, ra in a.iterrows() for _, rb in b.iterrows()]
    shaky = [label(r) for _, r in a.iterrows() if unstable(r)]
    checked = judge(pairs, claim.stat)
    verdict = outcome([p.rel for p in checked], claim.expect, bool(shaky))
    survivors = outcome([p.rel for p in judge(pairs, claim.stat, scored=False)], claim.expect)
    used = pd.concat([a, b])
    note = [n for n in (_why(verdict, checked, shaky, claim.expect, used, claim.stat), diverged_note(used)) if n]
    return Result(verdict, lines_text(used, claim.stat), "; ".join(map(pair_text, checked)),
                  beside_text(used, claim.stat), " · ".join(note), used, survivors)


def _one_per_line(rows: pd.DataFrame) -> pd.DataFrame:
    """Of several rows of one line (one config run in two experiments), the one with most seeds."""
    n = rows["seed_diverged"].map(lambda f: len(f) if isinstance(f, tuple) else 0) if len(rows) else []
    return (rows.assign(_n=n).sort_values("_n", ascending=False, kind="stable")
            .drop_duplicates(["algo", "init", "eta"]).drop(columns="_n").sort_index())


def _scan_verdict(checked: list[Pair], expect: str, shaky: bool) -> str:
    """A U scan's verdict from its pairs (``where`` = the U), see RULES_TEXT['by_u']."""
    seen: dict[tuple[str, str], set[str]] = {}
    at: dict[tuple[str, str], int] = {}
    for p in checked:
        if p.rel in ("above", "below", "level"):
            seen.setdefault((p.x, p.y), set()).add(p.rel)
            at[(p.x, p.y)] = at.get((p.x, p.y), 0) + 1
    if any({"above", "below"} <= rels for rels in seen.values()):
        return CHANGES
    if shaky or any(OPPOSITE[expect] in rels for rels in seen.values()):
        return FAILS
    if not at or max(at.values()) < 2:
        return FEW
    return HOLDS if all(rels == {expect} for rels in seen.values()) else NOT_SHOWN


def rule_by_u(rows: pd.DataFrame, claim: Claim) -> Result | None:
    """The `compare` test at each U of a scan (see RULES_TEXT['by_u']).

    The scan's question is whether a pair of lines keeps its relation from one U to another, so it
    is answered pair by pair, on the U where that pair is tested: a line with too few seeds at one
    U leaves its own pairs out there, it does not make the whole U undecided. Every pair at every
    U is one Holm family, so pure noise reads "changes with U" at most ALPHA of the time."""
    a_all, b_all = sides(rows, claim)
    us = sorted({float(u) for u in a_all["epochs"].dropna()}) if len(a_all) else []
    if len(us) < 2 or not len(b_all):
        return None
    free_mask = b_all["per_step"].fillna(False).astype(bool) if "per_step" in b_all else pd.Series(False, b_all.index)
    free = _one_per_line(b_all[free_mask])
    cells, pairs, used, shaky = [], [], [free], []
    for u in us:
        a = _one_per_line(a_all[a_all["epochs"] == u])
        b_u = _one_per_line(b_all[~free_mask & (b_all["epochs"] == u)])
        b = pd.concat([b_u, free])
        if not len(a) or not len(b):
            continue
        pairs += [(ra, rb, f"U={u:g}") for _, ra in a.iterrows() for _, rb in b.iterrows()]
        shaky += [label(r, True) for _, r in a.iterrows() if unstable(r)]
        cells.append((u, pd.concat([a, b_u])))
        used += [a, b_u]
    if len(cells) < 2:
        return None
    checked = judge(pairs, claim.stat, with_u=False)
    verdict = _scan_verdict(checked, claim.expect, bool(shaky))
    survivors = _scan_verdict(judge(pairs, claim.stat, scored=False), claim.expect, False)
    numbers = [f"U={u:g}: {lines_text(g, claim.stat, True)}" for u, g in cells]
    if len(free):
        numbers.append(f"per env step, every U: {lines_text(free, claim.stat)}")
    all_used = pd.concat(used)
    note = [_why(verdict, checked, shaky, claim.expect, all_used, claim.stat, True)]
    for why in (FEW, NOT_MEASURED):
        left = [f"{p.where} {p.x} − {p.y}" for p in checked if p.rel == why]
        note += [f"left out ({why}): {', '.join(left)}"] if left else []
    note.append(diverged_note(all_used, True))
    return Result(verdict, "; ".join(numbers), "; ".join(f"{p.where}: {pair_text(p)}" for p in checked),
                  beside_text(all_used, claim.stat, True), " · ".join(n for n in note if n), all_used, survivors)


def rule_dof_trend(rows: pd.DataFrame, claim: Claim) -> Result | None:
    rows = rows[rows["eta"] == claim.eta] if claim.eta is not None else rows
    cells = []
    for n_dof, g in rows.groupby("n_dof", sort=True):
        a, b = _one_per_line(pick(g, claim.a)), _one_per_line(pick(g, claim.b))
        if len(a) and len(b):
            exps = ", ".join(sorted(set(g["experiment"].astype(str)))) if "experiment" in g else ""
            cells.append((int(n_dof), a, b, exps))
    if not cells:
        return None
    used = pd.concat([pd.concat([a, b]) for _, a, b, _ in cells])

    def gap(cell, scored=True, sign=1.0):
        _, a, b, _ = cell
        groups = [values(r, claim.stat, scored) for _, r in a.iterrows()] + [
            values(r, claim.stat, scored) for _, r in b.iterrows()]
        return groups, [sign / len(a)] * len(a) + [-sign / len(b)] * len(b)

    def text(cell):
        est, lo, hi, _ = contrast(*gap(cell))
        ci = "" if pd.isna(lo) else f" [{num_text(lo)}, {num_text(hi)}]"
        return f"{cell[0]} DOF: gap {num_text(est)}{ci} ({cell[3]}: {lines_text(pd.concat(cell[1:3]), claim.stat)})"
    numbers = "; ".join(map(text, cells))
    if len(cells) < 2:
        return Result(NOT_MEASURED, numbers, note="one DOF only", used=used)

    def steps(scored: bool):
        out = []
        for lo_cell, hi_cell in zip(cells, cells[1:]):
            g_hi, c_hi = gap(hi_cell, scored)
            g_lo, c_lo = gap(lo_cell, scored, -1.0)
            est, lo, hi, p = contrast(g_hi + g_lo, c_hi + c_lo)
            few = any(len(v) < MIN_SEEDS for v in g_hi + g_lo)
            out.append((f"{lo_cell[0]}→{hi_cell[0]} DOF", est, lo, hi, math.nan if few else p))
        adj = holm([s[4] for s in out])
        rels = [FEW if pd.isna(q) else relation(s[1], q) for s, q in zip(out, adj)]
        return out, adj, rels
    out, adj, rels = steps(True)
    shaky = [label(r) for _, a, _, _ in cells for _, r in a.iterrows() if unstable(r)]
    verdict = outcome(rels, "above", bool(shaky))
    survivors = outcome(steps(False)[2], "above")
    word = {"above": "grows", "below": "shrinks", "level": "level"}
    pairs = "; ".join(f"{w}: change of the gap {num_text(e)}"
                      + ("" if pd.isna(lo) else f" [{num_text(lo)}, {num_text(hi)}]")
                      + ("" if pd.isna(q) else f", p {p_text(p)}, Holm {p_text(q)}") + f": {word.get(r, r)}"
                      for (w, e, lo, hi, p), q, r in zip(out, adj, rels))
    note = [f"{x} unstable: the claim needs its lead" for x in shaky] + [diverged_note(used)]
    return Result(verdict, numbers, pairs, beside_text(used, claim.stat), " · ".join(n for n in note if n), used,
                  survivors)


def rule_eta_trend(rows: pd.DataFrame, claim: Claim) -> Result | None:
    a = pick(rows, claim.a)
    if a["eta"].nunique() < 2:   # a context of one η is no η experiment
        return None
    has = a["seed_diverged"].map(lambda f: isinstance(f, tuple) and len(f) > 0)
    inside = a[(a["eta"] >= ETA_RANGE[0]) & (a["eta"] <= ETA_RANGE[1]) & has].sort_values("eta")
    numbers = lines_text(inside, claim.stat)
    outside = sorted({float(e) for e in a["eta"] if not ETA_RANGE[0] <= e <= ETA_RANGE[1]})
    off = f"η outside [{ETA_RANGE[0]}, {ETA_RANGE[1]}], not judged: {', '.join(f'{e:g}' for e in outside)}"
    if len(inside) < 2:
        return Result(NOT_MEASURED, numbers, note=f"fewer than 2 η in [{ETA_RANGE[0]}, {ETA_RANGE[1]}]", used=a)
    rs = [r for _, r in inside.iterrows()]
    pairs = list(zip(rs[1:], rs[:-1]))     # (larger η, smaller η)
    checked = judge(pairs, claim.stat)
    shaky = [label(r) for r in rs[1:] if unstable(r)]
    verdict = outcome([p.rel for p in checked], "above", bool(shaky))
    survivors = outcome([p.rel for p in judge(pairs, claim.stat, scored=False)], "above")
    note = [_why(verdict, checked, shaky, "above", inside, claim.stat), off if outside else "", diverged_note(inside)]
    return Result(verdict, numbers, "; ".join(map(pair_text, checked)), beside_text(inside, claim.stat),
                  " · ".join(n for n in note if n), inside, survivors)


def rule_diverges(rows: pd.DataFrame, claim: Claim) -> Result | None:
    a = pick(rows, claim.a)
    if a["eta"].nunique() < 2:
        return None
    def share(g: pd.DataFrame) -> tuple[int, int]:
        flags = [f for f in g["seed_diverged"] if isinstance(f, tuple)]
        return sum(map(sum, flags)), sum(map(len, flags))
    large = a[a["eta"] >= LARGE_ETA]
    small = a[a["eta"] <= 1.0]
    ds, ns = share(small)
    if not len(large):
        return Result(NOT_MEASURED, f"η ≤ 1: {ds} of {ns} diverged", note=f"no run at η ≥ {LARGE_ETA:g}", used=a)
    top = large[large["eta"] == large["eta"].max()]
    dl, nl = share(top)
    numbers = f"η={top['eta'].iloc[0]:g}: {dl} of {nl} diverged; η ≤ 1: {ds} of {ns} diverged"
    if nl < MIN_SEEDS or ns < MIN_SEEDS:
        return Result(FEW, numbers, "", beside_text(top, claim.stat), "", pd.concat([top, small]), "—")
    p = float(sps.fisher_exact([[dl, nl - dl], [ds, ns - ds]], alternative="greater").pvalue)
    verdict = HOLDS if p < ALPHA else FAILS if dl == 0 else NOT_SHOWN
    return Result(verdict, numbers, f"Fisher's exact p {p_text(p)}", beside_text(top, claim.stat), "",
                  pd.concat([top, small]), "—")


RULES: dict[str, Callable[[pd.DataFrame, Claim], Result | None]] = {
    "compare": rule_compare, "dof_trend": rule_dof_trend, "eta_trend": rule_eta_trend, "diverges": rule_diverges,
    "by_u": rule_by_u}
