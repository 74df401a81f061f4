"""The paper's claims as data, and their evaluation over a summary's contexts (issue 15 item 5).

A claim is one row of :data:`CLAIMS`: which figure, the lines it compares (``a`` against ``b``,
each an (algo, init) pair, ``*`` = any), the summary statistic it is judged on (the paper's own
metric for that figure), the rule, and the direction the paper reports. The rules
(:mod:`dpnlab.claim_rules`) are pure functions on the report's summary DataFrame
(:func:`dpnlab.report_data.summarize` with the experiment as a group key), so they are tested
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

from dpnlab.claim_rules import CONTEXT, RULES, STATS, Claim, Line, Result, label, sides
from dpnlab.report_data import without_u

DPNS: tuple[Line, ...] = (("ddpn", "none"), ("dpn", "none"))
DQNS: tuple[Line, ...] = (("dueling_dqn", "none"), ("dqn", "none"))
U_SCAN = ("task", "n_dof", "samples", "variant_but_u")  # the cells of a U scan, across experiments


CLAIMS: tuple[Claim, ...] = (
    Claim("fig5_dpn_above_dqn", "5", "DPN/DDPN above DQN/DDQN at ≈ 2000 samples (no demos)", "reacher",
          DPNS, DQNS, "final_train", "compare", "above"),
    Claim("fig5_more_dof", "5", "DPN's lead over DQN grows with the DOF", "reacher",
          DPNS, DQNS, "final_train", "dof_trend", "grows", context=("task", "variant", "epochs", "samples")),
    Claim("fig5_ddpn_ge_dpn", "5", "DDPN ≥ DPN (Dueling DPN outperformed DPN)", "reacher",
          (("ddpn", "none"),), (("dpn", "none"),), "final_train", "compare", "above"),
    Claim("fig6_larger_eta_faster", "6", "in η ∈ [0.01, 0.3] a larger η learns faster", "reacher",
          (("dpn", "none"), ("ddpn", "none")), (), "train_auc", "eta_trend", "increasing",
          context=(*CONTEXT, "algo"), eta=None),
    Claim("fig6_large_eta_diverges", "6", "a very large η diverges", "reacher",
          (("dpn", "none"), ("ddpn", "none")), (), "final_train", "diverges", "diverged",
          context=(*CONTEXT, "algo"), eta=None),
    Claim("fig7_lower_bellman", "7", "DPN/DDPN have a lower Bellman error than DQN/DDQN", "reacher",
          DPNS, DQNS, "bellman", "compare", "below"),
    Claim("fig7_lower_bellman_same_schedule", "7", "… also against DQN/DDQN under DPN's schedule and loss (the "
          "_episode lines: only the target differs)", "reacher",
          DPNS, (("dueling_dqn_episode", "none"), ("dqn_episode", "none")), "bellman", "compare", "below"),
    Claim("u_dpn_above_dqn", "5", "DPN/DDPN above DQN/DDQN, at every U of a U scan (the budget effect)",
          "reacher",
          DPNS, DQNS, "final_train", "by_u", "above at every U", context=U_SCAN),
    Claim("u_ddpn_ge_dpn", "5", "DDPN ≥ DPN, at every U of a U scan", "reacher",
          (("ddpn", "none"),), (("dpn", "none"),), "final_train", "by_u", "above at every U", context=U_SCAN),
    Claim("u_fig7_lower_bellman", "7", "DPN/DDPN have a lower Bellman error than DQN/DDQN, at every U of a U scan",
          "reacher",
          DPNS, DQNS, "bellman", "by_u", "below at every U", context=U_SCAN),
    Claim("demo_speeds_learning", "5, 9, 11", "demonstrations (init=demo) speed learning", "*",
          (("*", "demo"),), (("*", "none"),), "train_auc", "compare", "above", context=(*CONTEXT, "algo")),
    Claim("fig9_ddpn_above_ddqn", "9", "DDPN above DDQN on the handkerchief (with and without demos)", "handkerchief",
          (("ddpn", "*"),), (("dueling_dqn", "*"),), "final_train", "compare", "above", context=(*CONTEXT, "init"),
          split=("init", ("demo", "none"))),
    Claim("fig11_only_ddpn_init_folds", "11", "only DDPN with init folds the t-shirt", "tshirt",
          (("ddpn", "demo"),), None, "final_train", "compare", "above"),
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


def _agrees(verdict: str, expect: str) -> str:
    opposite = {"above": "below", "below": "above", "grows": "shrinks", "increasing": "decreasing",
                "diverged": "no divergence", "above at every U": "below at every U",
                "below at every U": "above at every U"}
    if verdict == expect:
        return "yes"
    return "no" if opposite.get(expect) == verdict else "undecided"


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
            out.append(_row(claim, Result("not measured", note=why), {}, None))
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
            out.append(_row(claim, Result("not measured", note=note, used=used), ctx | {key: v}, used))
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
            "seeds": ", ".join(f"{label(r, claim.rule == 'by_u')} {int(r['seeds'])}" for _, r in used.iterrows())
            if len(used) else "—",
            "numbers": res.numbers, "beside": res.beside, "verdict": res.verdict,
            "agrees": "—" if res.verdict == "not measured" else _agrees(res.verdict, claim.expect),
            "note": res.note}
