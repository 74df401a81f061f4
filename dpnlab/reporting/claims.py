"""The paper's claims as data, and their evaluation over a summary's contexts.

A claim is one row of :data:`CLAIMS`: which figure, the lines it compares (``a`` against ``b``,
each an (algo, init) pair, ``*`` = any), the summary statistic it is judged on (the paper's own
metric for that figure), the rule, and the direction the paper reports. The rules
(:mod:`dpnlab.reporting.claim_rules`) are pure functions on the report's summary DataFrame
(:func:`dpnlab.reporting.aggregate.claim_summary` with the experiment as a group key), so they are tested
without MLflow; :mod:`dpnlab.commands.claims` reads the store and writes ``claims.md`` /
``claims.csv``.

Every claim is judged once per *context* found in the summary (by default: experiment, task,
n_dof, variant, i.e. one budget), and a context counts only when it holds at least one line of
``a`` and one of ``b``; a claim that no context fits gets one "not measured" row. A claim that
names both halves of a split ("with and without demos": ``split=("init", ("demo", "none"))``)
also gets a "not measured" row for each half an experiment lacks, so a verdict on one half never
reads as the whole claim's.
"""

from __future__ import annotations

import pandas as pd

from dpnlab.reporting.aggregate import BELLMAN_ITERATIONS, FINAL_K, without_u
from dpnlab.reporting.claim_rules import (
    CHANGES,
    CONTEXT,
    ETA_RANGE,
    FAILS,
    FEW,
    HOLDS,
    LARGE_ETA,
    MIN_SEEDS,
    NOT_MEASURED,
    NOT_SHOWN,
    RULES,
    Claim,
    Line,
    Result,
    sides,
)
from dpnlab.reporting.claim_text import seeds_text
from dpnlab.reporting.verdict_stats import ALPHA

DPNS: tuple[Line, ...] = (("ddpn", "none"), ("dpn", "none"))
DQNS: tuple[Line, ...] = (("dueling_dqn", "none"), ("dqn", "none"))
# the DQNs under Algorithm 1's schedule and DPN's loss, in either reading (per episode, per iteration)
SAME_SCHEDULE: tuple[Line, ...] = (("dueling_dqn_episode", "none"), ("dqn_episode", "none"),
                                   ("dueling_dqn_iteration", "none"), ("dqn_iteration", "none"))
U_SCAN = ("task", "n_dof", "samples", "variant_but_u")  # the cells of a U scan, across experiments
NOT_LEARNING = ("random",)                              # a level to beat, not a baseline of "only DDPN ..."
STATS = {"final_train": f"train/avg_reward, final: mean of the last {FINAL_K} iterations per seed",
         "train_auc": "train/avg_reward, area under the learning curve over samples / the samples it spans",
         "bellman": f"bellman_error (on each learner's own D), mean over iterations 1-{BELLMAN_ITERATIONS}",
         "bellman_fixed_norm": f"bellman_error_fixed_norm (Eq. 18 on the task's fixed evaluation set, divided by mean "
                               f"|V̂(s)| there), mean over iterations 1-{BELLMAN_ITERATIONS}"}

_TEST = (f"Welch's two-sided t-test of mean(A) − mean(B) over the seeds, the pairs of one claim (row) corrected "
         f"together by Holm; a pair is **above**/**below** only when its Holm-adjusted p < {ALPHA:g}, in the "
         "direction of the difference, else **level** (no difference shown); shown per pair: the difference with "
         "Welch's 95 % interval, P(A>B) (Mann-Whitney U / (n·m), ties ½), p and Holm's p")
_SEEDS = (f"a line needs {MIN_SEEDS} scored seeds (finished + diverged) to be tested, else its pairs read **too few "
          f"seeds** (numbers shown); a line of {MIN_SEEDS} or more seeds of which more than half diverged is "
          "**unstable**")
RULES_TEXT = {
    "compare": f"A vs B on the claim's statistic, per pair of lines (a in A, b in B): {_TEST}. {_SEEDS}. The claim "
               "**does not hold** when a pair is significantly in the opposite direction or an A line is unstable; "
               "**holds** when every pair is in the paper's direction; **too few seeds** when a pair could not be "
               "tested; **not shown** otherwise (a pair level). Lines at the task's paper η (1) only. A claim on "
               "both halves of a split (Fig. 9: with and without demos) also gets a **not measured** row for each "
               "half an experiment with a verdict lacks, naming the missing line.",
    "dof_trend": "gap(n) = mean of A's line means − mean of B's line means at n DOF, per budget (U, samples) across "
                 "experiments, with its Welch–Satterthwaite 95 % interval; per step to the next DOF the change of "
                 f"the gap, Welch–Satterthwaite t-test, the steps Holm-corrected together (p < {ALPHA:g}): **holds** "
                 "(grows) when the gap rises significantly at every step, **does not hold** when it falls "
                 "significantly at one or an A line is unstable, **too few seeds** when a line has fewer than "
                 f"{MIN_SEEDS} seeds, **not shown** otherwise; **not measured** with fewer than 2 DOF values "
                 "holding both A and B.",
    "eta_trend": f"per algorithm, the η values in [{ETA_RANGE[0]}, {ETA_RANGE[1]}] (the paper's words; on its grid "
                 "0.01, 0.1, 0.5, 1.5, 3, 10, 20 that is 0.01 and 0.1) with scored seeds, learning speed = the "
                 "claim's statistic; each step to the next larger η is a pair (A: the larger η) tested as in "
                 "`compare`, the steps corrected together: **holds** (increasing) when every step is above, **does "
                 "not hold** when one is below or a larger-η line is unstable, **too few seeds** when a step could "
                 "not be tested, **not shown** otherwise; **not measured** with fewer than 2 such η.",
    "by_u": "the `compare` test at each U (epochs per target update) where A has lines at two U or more, across "
            "experiments of one task, DOF, sample budget and otherwise equal config, every pair at every U "
            "corrected together by Holm; B's lines at the same U, and B's per-env-step lines (learn.epochs unused) "
            "at every U; of two rows of one line at one U the one with more seeds. A pair that cannot be tested at "
            "a U (too few seeds, not measured) is left out there and named. **changes with U** when a pair is "
            "significantly above at one U and below at another; **does not hold** when a pair is significantly in "
            "the opposite direction at a U or an A line is unstable; **holds** (the paper's direction at every U) "
            "when every tested pair is in it at every U; **too few seeds** when no pair is tested at 2 U or more; "
            "**not shown** otherwise.",
    "diverges": f"per algorithm, diverged runs of the ended ones at the largest η ≥ {LARGE_ETA:g} in the store "
                "against those at η ≤ 1, Fisher's exact test (one-sided: more at the large η): **holds** (diverged) "
                f"when p < {ALPHA:g}, **does not hold** when no run of {MIN_SEEDS} or more at the large η diverged, "
                f"**too few seeds** with fewer than {MIN_SEEDS} ended runs on a side, **not shown** otherwise; **not "
                f"measured** without a run at η ≥ {LARGE_ETA:g}.",
}




CLAIMS: tuple[Claim, ...] = (
    Claim("fig5_dpn_above_dqn", "5", "DPN/DDPN above DQN/DDQN at ≈ 2000 samples (no demos)", "reacher",
          DPNS, DQNS, "final_train", "compare", "above"),
    Claim("fig5_more_dof", "5", "DPN's lead over DQN grows with the DOF", "reacher",
          DPNS, DQNS, "final_train", "dof_trend", "grows", context=("task", "variant", "epochs", "samples")),
    Claim("fig5_ddpn_ge_dpn", "5", "DDPN ≥ DPN (Dueling DPN outperformed DPN)", "reacher",
          (("ddpn", "none"),), (("dpn", "none"),), "final_train", "compare", "above"),
    Claim("fig6_larger_eta_faster", "6",
          "in a suitable range, i.e. [0.01, 0.3], a larger η resulted in faster learning", "reacher",
          (("dpn", "none"), ("ddpn", "none")), (), "train_auc", "eta_trend", "increasing",
          context=(*CONTEXT, "algo"), eta=None),
    Claim("fig6_large_eta_diverges", "6", "a very large η diverges", "reacher",
          (("dpn", "none"), ("ddpn", "none")), (), "final_train", "diverges", "diverged",
          context=(*CONTEXT, "algo"), eta=None),
    Claim("fig7_lower_bellman", "7", "DPN/DDPN have a lower Bellman error than DQN/DDQN", "reacher",
          DPNS, DQNS, "bellman_fixed_norm", "compare", "below"),
    Claim("fig7_lower_bellman_same_schedule", "7", "… also against DQN/DDQN under DPN's schedule and loss (the "
          "_episode and _iteration lines: only the target differs)", "reacher",
          DPNS, SAME_SCHEDULE, "bellman_fixed_norm", "compare", "below"),
    Claim("u_dpn_above_dqn", "5", "DPN/DDPN above DQN/DDQN, at every U of a U scan (the budget effect)",
          "reacher",
          DPNS, DQNS, "final_train", "by_u", "above", context=U_SCAN),
    Claim("u_ddpn_ge_dpn", "5", "DDPN ≥ DPN, at every U of a U scan", "reacher",
          (("ddpn", "none"),), (("dpn", "none"),), "final_train", "by_u", "above", context=U_SCAN),
    Claim("u_fig7_lower_bellman", "7", "DPN/DDPN have a lower Bellman error than DQN/DDQN, at every U of a U scan",
          "reacher",
          DPNS, DQNS, "bellman_fixed_norm", "by_u", "below", context=U_SCAN),
    Claim("demo_speeds_learning", "5, 9, 11", "demonstrations (init=demo) speed learning", "*",
          (("*", "demo"),), (("*", "none"),), "train_auc", "compare", "above", context=(*CONTEXT, "algo")),
    Claim("fig9_ddpn_above_ddqn", "9", "DDPN above DDQN on the handkerchief (with and without demos)", "handkerchief",
          (("ddpn", "*"),), (("dueling_dqn", "*"),), "final_train", "compare", "above", context=(*CONTEXT, "init"),
          split=("init", ("demo", "none"))),
    Claim("fig11_only_ddpn_init_folds", "11", "only DDPN with init folds the t-shirt", "tshirt",
          (("ddpn", "demo"),), None, "final_train", "compare", "above", not_b=NOT_LEARNING),
)


# ---------------------------------------------------------------------------------- evaluation
def _budget(used: pd.DataFrame) -> str:
    def vals(col: str, fmt=lambda v: f"{v:g}", rows: pd.DataFrame = used) -> str:
        if col not in rows:
            return "n/a"
        found = sorted({float(v) for v in rows[col].dropna()})
        return "/".join(fmt(v) for v in found) or "n/a"
    u = used[~used["per_step"].fillna(False).astype(bool)] if "per_step" in used else used   # per step: no U
    return (f"I={vals('iterations')}, U={vals('epochs', rows=u if len(u) else used)}, "
            f"{vals('samples', lambda v: f'{v:.0f}')} samples")


AGREES = {HOLDS: "yes", FAILS: "no", CHANGES: "no", NOT_SHOWN: "undecided", FEW: "undecided", NOT_MEASURED: "—"}


def holds_when(claim: Claim) -> str:
    """The claims table's "holds when", from the rule and the paper's direction."""
    return {"compare": f"every pair A {claim.expect} B", "by_u": f"every pair A {claim.expect} B at every U",
            "dof_trend": "A − B grows at every step to more DOF", "eta_trend": "each larger η above the smaller",
            "diverges": "more runs diverge at the largest η than at η ≤ 1"}[claim.rule]


def evaluate(summary: pd.DataFrame, claims: tuple[Claim, ...] = CLAIMS) -> pd.DataFrame:
    """One row per (claim, context) that fits, or one "not measured" row per claim none fits."""
    out = []
    if "variant" in summary.columns:
        summary = summary.assign(variant_but_u=summary["variant"].map(without_u))
    for claim in claims:
        rows = summary if claim.task == "*" else summary[summary["task"] == claim.task]
        keys = [k for k in claim.context if k in rows.columns]
        found = False
        for key, g in (rows.groupby(keys, dropna=False, sort=True) if len(rows) else []):
            res = RULES[claim.rule](g, claim)
            if res is None:
                continue
            found = True
            ctx = dict(zip(keys, key if isinstance(key, tuple) else (key,)))
            used = res.used if res.used is not None else g
            out.append(_row(claim, res, ctx, used))
        out += _missing_halves(claim, rows, keys, [r for r in out if r["claim"] == claim.id])
        if not found:
            why = "no experiment of the selection holds these lines" + (
                " at two η or more" if claim.rule in ("eta_trend", "diverges") else "")
            out.append(_row(claim, Result(NOT_MEASURED, note=why), {}, None))
    return pd.DataFrame(out)


def _missing_halves(claim: Claim, rows: pd.DataFrame, keys: list[str], done: list[dict]) -> list[dict]:
    """"not measured" rows for the halves of ``claim.split`` that an experiment with a verdict on
    another half lacks: the lines it holds of that half are shown, and the note names the side
    (``a`` or ``b``) that has none."""
    if claim.split is None or claim.split[0] not in keys or not done:
        return []
    key, values = claim.split
    base = [k for k in keys if k != key]
    judged = {tuple(str(r.get(k, "")) for k in ("experiment", "task")) for r in done}
    out = []
    for bkey, g in rows.groupby(base, dropna=False, sort=True):
        ctx = dict(zip(base, bkey if isinstance(bkey, tuple) else (bkey,)))
        if (str(ctx.get("experiment", "")), str(ctx.get("task", ""))) not in judged:
            continue
        for v in values:
            a, b = sides(g[g[key] == v], claim)
            if len(a) and len(b):
                continue
            suffix = "+demo" if v == "demo" else ""
            lacking = [", ".join(algo + suffix for algo, _ in ls) for ls, got in ((claim.a, a), (claim.b or (), b))
                       if not len(got) and ls]
            note = f"no {' and no '.join(lacking)} line ({key}={v}): this half of the claim is not run"
            used = pd.concat([a, b])
            out.append(_row(claim, Result(NOT_MEASURED, note=note, used=used), ctx | {key: v}, used))
    return out


def _row(claim: Claim, res: Result, ctx: dict, used: pd.DataFrame | None) -> dict:
    used = used if used is not None else pd.DataFrame()
    exps = sorted(set(used["experiment"].astype(str))) if "experiment" in used else []
    exps = exps or ([str(ctx["experiment"])] if ctx.get("experiment") else [])
    n_dof = ctx.get("n_dof")
    return {"claim": claim.id, "figure": claim.figure, "text": claim.text, "metric": STATS[claim.stat],
            "rule": claim.rule, "experiment": ", ".join(exps) or "—",
            "task": ctx.get("task", claim.task), "n_dof": "" if n_dof is None or pd.isna(n_dof) else int(n_dof),
            "variant": ctx.get("variant", "") or "",
            "budget": _budget(used) if len(used) else "—",
            "seeds": ", ".join(seeds_text(r, claim.rule == "by_u") for _, r in used.iterrows())
            if len(used) else "—",
            "numbers": res.numbers, "pairs": res.pairs, "beside": res.beside, "verdict": res.verdict,
            "survivors": res.survivors or res.verdict, "agrees": AGREES[res.verdict], "note": res.note}
