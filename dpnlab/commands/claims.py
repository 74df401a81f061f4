"""``dpnlab claims``: each claim of the paper, the runs it used, the numbers and a verdict.

Takes the arguments of ``dpnlab report`` (``report.experiment``, ``report.sweep``,
``report.filter``, ``report.by``, ``report.out``, ``tracking.uri``; no selection = every run of
the store), summarises the runs per experiment and group (:func:`dpnlab.reporting.aggregate.summarize`),
applies the rules of :mod:`dpnlab.reporting.claims` and writes ``claims.md`` and ``claims.csv`` into
``report.out`` (default ``runs/claims/<timestamp>/``), ``claims_readme.md``, the README's
table, and the runs used (``runs.csv``, ``metrics.csv.gz``: :mod:`dpnlab.store.archive`), so that
``dpnlab import`` of that folder into an empty store gives the same verdicts anywhere. The
rules are data and pure functions (:mod:`dpnlab.reporting.claims`); the files' text is here.
Bad input: one line, exit 2, nothing written.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from dpnlab import console
from dpnlab.commands import report
from dpnlab.errors import ConfigError
from dpnlab.reporting import claim_rules, claims
from dpnlab.reporting.aggregate import FINAL_K, GROUP, claim_summary
from dpnlab.rundir import stamped_dir
from dpnlab.store import archive
from dpnlab.store.tracking import runs_root


def _out_dir(out: str | None) -> Path:
    return Path(out) if out else stamped_dir(runs_root() / "claims")


def markdown(table: pd.DataFrame, selection: dict[str, str]) -> str:
    """claims.md: the rules, the claims table, then one row per verdict."""
    head = ["# The paper's claims, verdicts computed from the store", ""]
    head += [f"- {k}: `{v}`" for k, v in selection.items() if v]
    head += ["- a line's seeds: the runs that ended, finished or diverged (`seeds`: finished n of m); a diverged "
             "seed is scored by its last finite values (its curve held there to the line's last iteration; none "
             "finite: the line's worst value), marked † in `numbers`; running, failed and killed runs are no seeds",
             f"- `numbers`: per line the mean over its seeds, the 95 % Student t interval of the mean and each "
             f"seed's value (by seed); final = mean of the last {FINAL_K} iterations per seed, the last iteration "
             "and the area under the curve beside it (`beside`)",
             "- `pairs`: per pair of lines A − B, the difference of the means, Welch's 95 % interval, P(A>B) and "
             "the test that decides (see the rules)",
             f"- `verdict`: {', '.join(claim_rules.VERDICTS)}; `survivors`: the same rule on the finished seeds "
             "alone (diverged seeds dropped), shown and never the verdict",
             "- `agrees`: yes when the claim holds, no when it does not hold (or changes with U), undecided when "
             "not shown or too few seeds",
             "- `beside`: the other statistics, the greedy eval and the outcome metrics, shown and never used for "
             "the verdict", "", "## Rules", ""]
    head += [f"- `{k}`: {v}" for k, v in claims.RULES_TEXT.items()]
    head += ["", "## Claims", "", "| claim | figure | claim (paper) | lines A | lines B | metric | rule | holds when |",
             "|---|---|---|---|---|---|---|---|"]
    fmt = lambda lines: "every other line" if lines is None else "—" if not lines else ", ".join(
        f"{a}+demo" if i == "demo" else (a if i == "none" else f"{a} (init {i})") for a, i in lines)
    b_text = lambda c: fmt(c.b) + (f" but {', '.join(c.not_b)}" if c.b is None and c.not_b else "")
    head += [f"| {c.id} | {c.figure} | {c.text} | {fmt(c.a)} | {b_text(c)} | {claims.STATS[c.stat]} | {c.rule} | "
             f"{claims.holds_when(c)} |" for c in claims.CLAIMS]
    cols = ["claim", "experiment", "n_dof", "variant", "budget", "seeds", "verdict", "survivors", "agrees", "numbers",
            "pairs", "beside", "note"]
    body = table[cols].to_markdown(index=False) if len(table) else "(no claims)"
    return "\n".join(head) + "\n\n## Verdicts\n\n" + body + "\n"


def readme_table(table: pd.DataFrame) -> str:
    """claims_readme.md: the verdicts as the README shows them (claim, runs used, numbers, verdict).

    The README's claims table is this text verbatim (``tests/test_claims.py`` checks it against the
    committed ``docs/results/claims/claims_readme.md``), so it is output, never prose."""
    text = {c.id: c.text for c in claims.CLAIMS}
    lines = ["| claim (paper) | experiment | budget | seeds (finished of ended) | numbers (the claim's statistic: "
             "mean [95 % interval] (seeds)) | pairs (A − B) | verdict | survivors only | agrees |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in table.to_dict("records"):
        cells = [f"{text.get(r['claim'], r['claim'])} (`{r['claim']}`)", r.get("experiment") or "—",
                 r.get("budget") or "—", r.get("seeds") or "—", r.get("numbers") or "—", r.get("pairs") or "—",
                 f"**{r['verdict']}**", r.get("survivors") or "—", r.get("agrees") or "—"]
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
    summary = claim_summary(runs, metrics, keys=["experiment", *GROUP])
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
