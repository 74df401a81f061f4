"""``dpnlab claims``: each claim of the paper, the runs it used, the numbers and a verdict.

Takes the arguments of ``dpnlab report`` (``report.experiment``, ``report.sweep``,
``report.filter``, ``report.by``, ``report.out``, ``tracking.uri``; no selection = every run of
the store), summarises the runs per experiment and group (:func:`dpnlab.report_data.summarize`),
applies the rules of :mod:`dpnlab.claims` and writes ``claims.md`` and ``claims.csv`` into
``report.out`` (default ``runs/claims/<timestamp>/``), ``claims_readme.md``, the README's
table, and the runs used (``runs.csv``, ``metrics.csv.gz``: :mod:`dpnlab.archive`), so that
``dpnlab import`` of that folder into an empty store gives the same verdicts anywhere. The
rules are data and pure functions (:mod:`dpnlab.claims`); the files' text is here.
Bad input: one line, exit 2, nothing written.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pandas as pd

from dpnlab import archive, claim_rules, claims, console, report
from dpnlab.config import ConfigError
from dpnlab.report_data import GROUP, summarize
from dpnlab.tracking import runs_root


def _out_dir(out: str | None) -> Path:
    if out:
        return Path(out)
    base = runs_root() / "claims" / time.strftime("%Y%m%d-%H%M%S")
    path, n = base, 1
    while path.exists():
        path, n = base.with_name(f"{base.name}-{n}"), n + 1
    return path


def markdown(table: pd.DataFrame, selection: dict[str, str]) -> str:
    """claims.md: the rules, the claims table, then one row per verdict."""
    head = ["# The paper's claims, verdicts computed from the store", ""]
    head += [f"- {k}: `{v}`" for k, v in selection.items() if v]
    head += ["- statistics over FINISHED runs, one per seed (see the report's summary.md); intervals: 95 % "
             "percentile bootstrap of the mean over seeds", "- `agrees`: yes when the verdict is the paper's "
             "direction, no when it is the opposite, undecided otherwise (level, mixed, too few seeds)",
             "- `beside`: the greedy eval and the outcome metrics, shown and never used for the verdict", "",
             "## Rules", ""]
    head += [f"- `{k}`: {v}" for k, v in claim_rules.RULES_TEXT.items()]
    head += ["", "## Claims", "", "| claim | figure | claim (paper) | lines A | lines B | metric | rule | holds when |",
             "|---|---|---|---|---|---|---|---|"]
    fmt = lambda lines: "every other line" if lines is None else "—" if not lines else ", ".join(
        f"{a}+demo" if i == "demo" else (a if i == "none" else f"{a} (init {i})") for a, i in lines)
    head += [f"| {c.id} | {c.figure} | {c.text} | {fmt(c.a)} | {fmt(c.b)} | {claim_rules.STATS[c.stat]} | {c.rule} | "
             f"{c.expect} |" for c in claims.CLAIMS]
    cols = ["claim", "experiment", "n_dof", "variant", "budget", "seeds", "verdict", "agrees", "numbers", "beside",
            "note"]
    body = table[cols].to_markdown(index=False) if len(table) else "(no claims)"
    return "\n".join(head) + "\n\n## Verdicts\n\n" + body + "\n"


def readme_table(table: pd.DataFrame) -> str:
    """claims_readme.md: the verdicts as the README shows them (claim, runs used, numbers, verdict).

    The README's claims table is this text verbatim (``tests/test_claims.py`` checks it against the
    committed ``docs/results/claims/claims_readme.md``), so it is output, never prose."""
    text = {c.id: c.text for c in claims.CLAIMS}
    lines = ["| claim (paper) | experiment | budget | seeds | numbers (the claim's statistic) | verdict | agrees |",
             "|---|---|---|---|---|---|---|"]
    for r in table.to_dict("records"):
        cells = [f"{text.get(r['claim'], r['claim'])} (`{r['claim']}`)", r.get("experiment") or "—",
                 r.get("budget") or "—", r.get("seeds") or "—", r.get("numbers") or "—",
                 f"**{r['verdict']}**", r.get("agrees") or "—"]
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    try:
        opts = report.parse_args(argv)
        if opts.report.out:
            report.check_out(Path(opts.report.out))
        client, runs, metrics, warnings = report.collect(
            opts, dedupe_keys=["experiment", "task", "n_dof", "algo", "init", "eta", "variant", "seed"])
    except ConfigError as err:
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    report.warn(warnings)
    summary = summarize(runs, metrics, keys=["experiment", *GROUP])
    table = claims.evaluate(summary)
    out = _out_dir(opts.report.out)
    out.mkdir(parents=True, exist_ok=True)
    selection = {k: v for k, v in report.selection_text(opts).items() if k != "report.threshold"}
    text = markdown(table, selection)
    if warnings:
        text = text.replace("\n## Rules", "".join(f"- warning: {w}\n" for w in warnings) + "\n## Rules", 1)
    (out / "claims.md").write_text(text)
    table.to_csv(out / "claims.csv", index=False)
    (out / "claims_readme.md").write_text(readme_table(table))
    archive.write(out, client, runs)     # the runs behind the verdicts: `dpnlab import` them to recompute
    rows = table.to_dict("records")
    console.console.print(console.table(f"claims ({len(rows)} rows)", rows,
                                        ["claim", "experiment", "n_dof", "budget", "verdict", "agrees"]))
    console.console.print(f"claims: {out / 'claims.md'}, {out / 'claims.csv'}, {out / 'claims_readme.md'}")
    return 0
