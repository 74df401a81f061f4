"""The results page (``docs/results/README.md``) and the README's results block, as text.

Why a page of its own: the published figures, tables and verdicts used to be prose written by
hand beside the reports, and they drifted from the data behind them (spliced claims tables,
dated snapshot folders). Here every line of the page is computed from what ``dpnlab results``
(:mod:`dpnlab.commands.results`) has just rebuilt from the committed archives: the reports'
runs, metric histories and summaries, and the claims table. Nothing here reads the store or
the disk; the command hands the tables in, so the page is testable on hand-made frames.

Per paper figure (:data:`SECTIONS`): each preset that shows it, the command that reruns it,
its budget (I, U, samples), a table with one row per line and its per-seed values, the figure,
and the verdict rows of that figure's claims. Then the paper's Tables 1–3 (which preset runs
each as printed) and what this rebuild changed in the verdicts (old → new).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from dpnlab.reporting import aggregate, stability, verdict_stats
from dpnlab.reporting.claim_text import label
from dpnlab.reporting.plots import notes

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
CHANGES_BEGIN, CHANGES_END = "<!-- changes:begin -->", "<!-- changes:end -->"

#: a preset's report selection where it is not ``report.experiment=<preset>``: the U scan's
#: cells U = 3 and 80 are runs of fig5_cpu and fig5_u80_5dof (conf/experiment/fig5_uscan.yaml)
REPORT_ARGS: dict[str, tuple[str, ...]] = {
    "fig5_uscan": ("report.experiment=fig5_cpu,fig5_uscan,fig5_u80_5dof", "report.filter=params.`init.name` = 'none'"),
}

#: the statistic a section's per-seed table shows: (title, the summary's columns prefix)
STATS = {"final_train": f"final train reward (mean of the last {aggregate.FINAL_K} iterations)",
         "train_auc": "train reward, area under the curve over samples / its span",
         "bellman_fixed_norm": "Eq. 18 on the fixed evaluation set / mean |V|, iterations 1–15"}


@dataclass(frozen=True)
class Section:
    figure: str
    title: str
    presets: tuple[str, ...]        # the paper's budget first, then the cut ones
    claims: tuple[str, ...]
    image: str = "curves.png"
    stat: str = "final_train"


SECTIONS: tuple[Section, ...] = (
    Section("5", "Fig. 5: reacher, DPN/DDPN against DQN/DDQN", ("fig5_u80_5dof", "fig5_u80_iteration",
            "fig5_u80_control", "fig5_uscan", "fig5", "fig5_cpu",
            "fig5_cpu_15dof", "fig5_cpu_25dof"), ("fig5_dpn_above_dqn", "fig5_more_dof", "fig5_ddpn_ge_dpn",
            "u_dpn_above_dqn", "u_ddpn_ge_dpn", "demo_speeds_learning")),
    Section("6", "Fig. 6: the learning rate η", ("fig6_eta", "fig6_eta_cpu"),
            ("fig6_larger_eta_faster", "fig6_large_eta_diverges"), image="eta.png", stat="train_auc"),
    Section("7", "Fig. 7: Bellman error", ("fig5_u80_5dof", "fig5_u80_iteration", "fig5_u80_control", "fig5_uscan",
                                           "fig7_bellman", "fig7_bellman_cpu"),
            ("fig7_lower_bellman", "fig7_lower_bellman_same_schedule", "u_fig7_lower_bellman"),
            image="bellman.png", stat="bellman_fixed_norm"),
    Section("9", "Fig. 9: flipping a handkerchief", ("fig9_handkerchief", "fig9_handkerchief_cpu"),
            ("fig9_ddpn_above_ddqn", "demo_speeds_learning")),
    Section("11", "Fig. 11: folding a t-shirt", ("fig11_tshirt", "fig11_tshirt_cpu"),
            ("fig11_only_ddpn_init_folds", "demo_speeds_learning")),
    Section("", "Other presets", ("ablation_cpu", "fig5_cpu_zero_x"), ()),
)
#: the paper's hyper-parameter tables and the preset that runs each as printed
TABLES = (("Table 1", "reacher (Fig. 5–7)", "fig5_u80_5dof"), ("Table 2", "handkerchief (Fig. 9)", "fig9_handkerchief"),
          ("Table 3", "t-shirt (Fig. 11)", "fig11_tshirt"))


@dataclass
class Rebuilt:
    """One preset's report as rebuilt: its selection, the prepared runs, metrics, summary."""
    preset: str
    runs: pd.DataFrame
    metrics: pd.DataFrame
    summary: pd.DataFrame
    args: tuple[str, ...] = ()

    def experiments(self) -> set[str]:
        return set(self.runs["experiment"].astype(str))


def report_args(preset: str) -> tuple[str, ...]:
    return REPORT_ARGS.get(preset, (f"report.experiment={preset}",))


def _cell(v) -> str:
    return str(v).replace("|", "\\|").replace("\n", " ")


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows])


def _num(v, fmt: str = "+.3f") -> str:
    return "n/a" if v is None or pd.isna(v) else format(float(v), fmt)


def _values(col: pd.Series, fmt) -> str:
    found = sorted({float(v) for v in col.dropna()})
    return "/".join(fmt(v) for v in found) or "n/a"


def budget(summary: pd.DataFrame) -> str:
    """I, U and samples of a summary's lines (several values joined by ``/``; the per-step DQNs'
    U is unused, so left out where other lines have one)."""
    learned = summary[~summary["per_step"].astype(bool)] if "per_step" in summary else summary
    learned = learned if len(learned) else summary
    short = lambda v: f"{v:g}"
    return (f"I={_values(summary['iterations'], short)}, U={_values(learned['epochs'], short)}, "
            f"{_values(summary['samples'], lambda v: f'{v:.0f}')} samples")


def _per_seed(r: dict, stat: str) -> str:
    """``s<seed> value`` for each ended seed, a diverged one marked † (scored by its last finite
    value, as the claims score it: never silently dropped); the seeds still running or killed
    are counted in the seeds column."""
    ids, flags, values = (r.get(k) or () for k in ("seed_ids", "seed_diverged", f"{stat}_values"))
    cells = [f"{'s?' if pd.isna(seed) else f's{int(seed)}'} {_num(v)}{'†' if bad else ''}"
             for seed, bad, v in zip(ids, flags, values)]
    return ", ".join(cells) or "—"


def seed_table(built: Rebuilt, stat: str) -> str:
    """One row per line: seeds ended of runs, the claims' per-seed scores of ``stat``
    (:func:`dpnlab.reporting.aggregate.claim_summary`: the very numbers the verdicts are computed on),
    their mean and the t interval of the mean."""
    runs = built.runs if "variant" in built.runs else built.runs.assign(variant="")
    keys = [k for k in aggregate.GROUP if k in runs.columns]
    summary = aggregate.claim_summary(runs, built.metrics, keys)
    title = STATS[stat]
    several = {k: summary[k].nunique(dropna=True) > 1 for k in ("n_dof", "eta") if k in summary}
    rows = []
    for s in summary.to_dict("records"):
        name = label(s)
        if several.get("eta") and "η=" not in name:
            name += f" η={s['eta']:g}"
        if several.get("n_dof") and not pd.isna(s["n_dof"]):
            name = f"{int(s['n_dof'])} DOF {name}"
        if s.get("variant"):
            name += f" [{s['variant']}]"
        counted = int(s["runs"]) - int(s["duplicate"])
        others = ", ".join(f"{int(s[k])} {k}" for k in aggregate.STATES if k != "duplicate" and s[k])
        seeds = f"{int(s['seeds'])} finished of {counted}" + (f" ({others})" if others else "")
        vals = verdict_stats.finite(s.get(f"{stat}_values") or ())
        lo, hi = verdict_stats.mean_interval(vals)
        ci = "" if pd.isna(lo) else f" [{_num(lo)}, {_num(hi)}]"
        rows.append([name, seeds, _per_seed(s, stat), (_num(vals.mean()) if len(vals) else "n/a") + ci])
    return _table(["line", "seeds", f"{title}, per seed († diverged, scored)", "mean [95 % t interval]"], rows)


def _lines(seeds: str) -> str:
    """A claims row's lines less their seed counts (``ddpn+demo 2, ddpn 2 of 3`` → ``ddpn, ddpn+demo``),
    so that a row is found again when only its seed counts changed."""
    names = {re.sub(r"\s+\d+(\s+of\s+\d+)?$", "", p.strip()) for p in str(seeds).split(", ")}
    return ", ".join(sorted(n for n in names if n and n != "—"))


def _keyed(table: pd.DataFrame) -> dict[tuple, str]:
    """(claim, experiment, budget, lines) -> verdict: what identifies a verdict row across
    rebuilds (``variant`` does not: it names what differs in the whole claims selection)."""
    out: dict[tuple, str] = {}
    for r in table.to_dict("records"):
        key = (*(str(r.get(k, "")) for k in ("claim", "experiment", "budget")), _lines(r.get("seeds", "")))
        out.setdefault(key, str(r.get("verdict", "")))
    return out


def changes(old: pd.DataFrame | None, new: pd.DataFrame) -> str:
    """The verdict rows that differ between the claims table this rebuild overwrote and its own:
    changed verdicts, rows gone (new verdict —) and rows new (old —), the new table's order first."""
    if old is None:
        return "No earlier claims table: every row is new."
    before, after = _keyed(old), _keyed(new)
    rows = [[f"`{k[0]}`", k[1], k[2], k[3] or "—", f"{before.get(k, '—')} → {after.get(k, '—')}"]
            for k in [*after, *(k for k in before if k not in after)] if before.get(k, "—") != after.get(k, "—")]
    same = sum(1 for k, v in after.items() if before.get(k) == v)
    head = f"{len(rows)} row(s) changed, {same} kept their verdict."
    cols = ["claim", "experiment", "budget", "lines", "verdict old → new"]
    return head + (f"\n\n{_table(cols, rows)}" if rows else "")


def kept_changes(old_page: str | None) -> str | None:
    """The change-log of the page being overwritten (between its markers), or None."""
    if not old_page or CHANGES_BEGIN not in old_page or CHANGES_END not in old_page:
        return None
    return old_page.split(CHANGES_BEGIN, 1)[1].split(CHANGES_END, 1)[0].strip("\n")


def _claim_rows(claims: pd.DataFrame, ids: tuple[str, ...], experiments: set[str]) -> pd.DataFrame:
    """The rows of ``ids`` whose experiments are all among ``experiments`` (or none: not measured)."""
    def fits(r) -> bool:
        exps = {e.strip() for e in str(r["experiment"]).split(",") if e.strip() and e.strip() != "—"}
        return r["claim"] in ids and exps <= experiments
    return claims[claims.apply(fits, axis=1)] if len(claims) else claims


def verdict_table(rows: pd.DataFrame) -> str:
    cols = ["claim", "experiment", "variant", "seeds", "numbers", "verdict", "agrees"]
    cell = {"claim": lambda v: f"`{v}`", "verdict": lambda v: f"**{v}**"}
    return _table(cols, [[cell.get(c, str)(r.get(c) or "—") for c in cols] for r in rows.to_dict("records")])


def code(text: str) -> str:
    """``text`` as one inline code span, also where it holds a backtick (an MLflow filter names
    ``params.`init.name```): markdown then needs a longer fence around it, padded with spaces."""
    return f"`` {text} ``" if "`" in text else f"`{text}`"


def _preset_block(built: Rebuilt, section: Section) -> list[str]:
    p = built.preset
    quoted = " ".join(a if " " not in a else f'"{a}"' for a in built.args)
    out = [f"### `{p}`", ""] + ([notes(built.runs), ""] if notes(built.runs) else [])
    publish = code(f"dpnlab report {quoted} report.out=docs/results/{p}")
    out += [f"- rerun: `dpnlab sweep experiment={p}`; publish: {publish}, then `make results`",
            f"- budget: {budget(built.summary)}; runs: {len(built.runs)}; report: [summary]({p}/summary.md), "
            f"[runs]({p}/runs.csv)", "", seed_table(built, section.stat), "",
            f"![{p} {section.image}]({p}/{section.image})", ""]
    return out


def stability_block(built: dict[str, Rebuilt]) -> list[str]:
    """Algorithm 1's two readings at U=80: per reading and line how the runs ended and how fast
    their preferences grew, and the outcome of the stated rule (:mod:`dpnlab.reporting.stability`)."""
    here = [built[p] for p in stability.PRESETS if p in built]
    if not here:
        return []
    t = _reading_table(built)
    rows = [[r["reading"], r["algo"], r["runs"], r["finished"], r["diverged"], r["stopped"],
             _num(r["late_growth"], ".3f"), _num(r["last_size"], ".1f"), _num(r["max_loss"], ".3g")]
            for r in t.to_dict("records")]
    return ["## Algorithm 1's two readings at U=80: which is stable", "",
            "From " + ", ".join(f"`{b.preset}`" for b in here) + " (why: [../runaway.md](../runaway.md)). Late growth: "
            "of max |P| (or |Q|) on D per target update over a run's second half, median over its runs; n/a where a "
            "run predates the per-target-update diagnostics.", "",
            _table(["reading", "line", "runs", "finished", "diverged", "stopped", "late growth", "last max |P|",
                    "largest last-epoch loss"], rows), "", stability.RULE, "",
            f"**Outcome: {stability.choice(t)}**", ""]


def _head(built: dict[str, Rebuilt], stale: list[str]) -> list[str]:
    rebuilt = ", ".join(f"`{p}` ({len(b.runs)} runs)" for p, b in sorted(built.items())) or "none"
    return ["# Results", "", "Generated by `dpnlab results` (`make results`): do not edit. Every folder here that "
            "holds a report's archive (`runs.csv`, `metrics.csv.gz`) is imported into an empty store; its report, the "
            "claims ([claims/claims.md](claims/claims.md), [claims/claims.csv](claims/claims.csv)), this page and the "
            "README's results block are regenerated from it. Rebuild: `make results`.", "",
            f"- rebuilt from archives: {rebuilt}",
            "- reports without an archive (not rebuilt, not linked): " + (", ".join(f"`{s}`" for s in stale) or "none"),
            ""]


def _reading_table(built: dict[str, Rebuilt]) -> pd.DataFrame:
    here = [built[p] for p in stability.PRESETS if p in built]
    if not here:
        return stability.table(pd.DataFrame(), pd.DataFrame())
    return stability.table(pd.concat([b.runs for b in here], ignore_index=True),
                           pd.concat([b.metrics for b in here], ignore_index=True))


def _preset_cell(preset: str, won: str | None) -> str:
    """A table's preset; Table 1's as printed is two presets, one per reading of Algorithm 1,
    and the one the stability rule picked is marked (:mod:`dpnlab.reporting.stability`)."""
    if preset not in stability.READINGS:
        return f"`{preset}`"
    cells = [f"`{p}` (per {r}{', the stable reading' if r == won else ''})" for p, r in stability.READINGS.items()]
    return ", ".join(cells) + ("" if won else "; the stable reading: not decided")


def _shown_preset(preset: str, won: str | None) -> str:
    """The preset whose budget and lines a table's row shows: Table 1's stable reading once decided."""
    if preset not in stability.READINGS:
        return preset
    return next((p for p, r in stability.READINGS.items() if r == won), preset)


def _tail(built: dict[str, Rebuilt], change_log: str) -> list[str]:
    won = stability.chosen(_reading_table(built))   # the rule's table, computed once for the rows
    shown = {p: _shown_preset(p, won) for _, _, p in TABLES}
    tables = [[t, task, _preset_cell(p, won), budget(built[shown[p]].summary) if shown[p] in built
               else "not yet rebuilt", len(built[shown[p]].summary) if shown[p] in built else "—"]
              for t, task, p in TABLES]
    return ["## Tables 1–3: the paper's budgets", "",
            _table(["table", "task", "preset (as printed)", "budget run", "lines"], tables), "",
            "## What this rebuild changed", "", "The verdict rows of the claims table this rebuild replaced, against "
            "its own (a rebuild that changes no row keeps the list of the last one that did).", "",
            CHANGES_BEGIN, change_log, CHANGES_END, ""]


def page(built: dict[str, Rebuilt], claims: pd.DataFrame, change_log: str, stale: list[str]) -> str:
    """The whole results page. ``stale``: folders holding a report but no archive (not rebuilt).
    A claims row is shown under the first figure whose claims and rebuilt experiments it fits,
    and under every later one it fits too; rows that fit none are listed after the figures."""
    listed = {p for s in SECTIONS for p in s.presets}
    out, shown = _head(built, stale), set()
    for section in [*SECTIONS, Section("", "More presets", tuple(sorted(set(built) - listed)), ())]:
        here = [built[p] for p in section.presets if p in built]
        missing = [p for p in section.presets if p not in built]
        if not here and not missing:
            continue
        out += [f"## {section.title}", ""]
        for b in here:
            out += _preset_block(b, section)
        if missing:
            out += ["Not yet rebuilt (no archive): rerun with " + ", ".join(
                f"`dpnlab sweep experiment={p}`" for p in missing) + ".", ""]
        rows = _claim_rows(claims, section.claims, set().union(*(b.experiments() for b in here)))
        if len(rows):
            shown |= set(rows.index)
            out += ["Verdicts (the rules: [claims/claims.md](claims/claims.md)):", "", verdict_table(rows), ""]
    out += stability_block(built)
    rest = claims.drop(index=sorted(shown))
    if len(rest):
        out += ["## Verdicts of no figure above", "", verdict_table(rest), ""]
    return "\n".join(out + _tail(built, change_log))


def seed_range(seeds: str) -> str:
    """``ddpn 2 of 3, dqn 5 of 5`` → ``2–5``: the ended seeds of a claim's lines, fewest to most."""
    ended = [int(n) for n in re.findall(r"(\d+) of \d+", seeds)]
    if not ended:
        return "—"
    return f"{min(ended)}" if min(ended) == max(ended) else f"{min(ended)}–{max(ended)}"


def readme_block(claims: pd.DataFrame, page_link: str) -> str:
    """The README's results block: one line per verdict row, and where the rest is."""
    lines = [BEGIN, "", "Generated by `make results`; one line per verdict: verdict, claim, experiment "
             "[variant], the fewest and most ended seeds of its lines (each line's count: the results page).", ""]
    for r in claims.to_dict("records"):
        where = (r.get("experiment") or "—") + (f" [{r['variant']}]" if r.get("variant") else "")
        lines.append(f"- **{r['verdict']}** `{r['claim']}` ({r.get('text', '')}): {where}; "
                     f"seeds {seed_range(r.get('seeds') or '')}")
    lines += ["", f"Figures, per-seed tables, budgets and how to rerun each preset: [{page_link}]({page_link}).",
              "", END]
    return "\n".join(lines)


def replace_block(text: str, block: str, where: Path) -> str:
    """``text`` with its results block (markers included) replaced by ``block``; a ValueError
    naming ``where`` if the markers are missing or out of order."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"readme: {where} has no {BEGIN} ... {END} block (readme=none leaves it)")
    return text[:start] + block + text[end + len(END):]


def link(target: Path, frm: Path) -> str:
    """``target`` relative to the folder of ``frm``, with forward slashes."""
    return Path(os.path.relpath(target.resolve(), frm.resolve().parent)).as_posix()
