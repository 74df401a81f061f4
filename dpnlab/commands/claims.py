"""``dpnlab claims``: each claim of the paper, the runs it used, the numbers and a verdict.

Takes the arguments of ``dpnlab report`` (``report.experiment``, ``report.sweep``,
``report.filter``, ``report.by``, ``report.out``, ``tracking.uri``; no selection = every run of
the store), summarises the runs per experiment and group (:func:`dpnlab.report_data.summarize`),
applies the rules of :mod:`dpnlab.claims` and writes ``claims.md`` and ``claims.csv`` into
``report.out`` (default ``runs/claims/<timestamp>/``). Bad input: one line, exit 2, nothing
written.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from dpnlab import claims, console, report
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


def main(argv: list[str]) -> int:
    try:
        opts = report.parse_args(argv)
        if opts.report.out:
            report.check_out(Path(opts.report.out))
        _, runs, metrics, warnings = report.collect(opts, dedupe_keys=["experiment", "task", "n_dof", "algo",
                                                                       "init", "eta", "variant", "seed"])
    except ConfigError as err:
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    report.warn(warnings)
    summary = summarize(runs, metrics, keys=["experiment", *GROUP])
    table = claims.evaluate(summary)
    out = _out_dir(opts.report.out)
    out.mkdir(parents=True, exist_ok=True)
    selection = {k: v for k, v in report.selection_text(opts).items() if k != "report.threshold"}
    text = claims.markdown(table, selection)
    if warnings:
        text = text.replace("\n## Rules", "".join(f"- warning: {w}\n" for w in warnings) + "\n## Rules", 1)
    (out / "claims.md").write_text(text)
    table.to_csv(out / "claims.csv", index=False)
    (out / "claims_readme.md").write_text(claims.readme_table(table))
    rows = table.to_dict("records")
    console.console.print(console.table(f"claims ({len(rows)} rows)", rows,
                                        ["claim", "experiment", "n_dof", "budget", "verdict", "agrees"]))
    console.console.print(f"claims: {out / 'claims.md'}, {out / 'claims.csv'}, {out / 'claims_readme.md'}")
    return 0
