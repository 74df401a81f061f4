"""``dpnlab results [root=docs/results] [readme=README.md]``: every published result rebuilt
from the archives committed under ``root``, in one command (``make results``).

Why: the results were assembled by hand from stores that no longer exist (claims tables
spliced from several, dated snapshot folders); what a reader sees could not be traced to data
in the repository. This command starts from an empty temporary store, imports every folder of
``root`` that holds a report's archive (``runs.csv``, ``metrics.csv.gz``:
:func:`dpnlab.store.archive.import_dirs`), regenerates each one's report into that folder (the
functions ``dpnlab report report.experiment=<preset> report.out=<folder>`` runs), the claims
into ``root/claims/`` (``dpnlab claims``: claims.csv, claims.md), the results page
``root/README.md`` (:mod:`dpnlab.reporting.results_page`) and the block between the results markers of
``readme`` (``readme=none`` leaves it). The page's change-log compares the committed claims
table (:func:`old_claims`) with the new one.

Everything is made in a staging folder first and copied over only once all of it is made, and
only files whose bytes change are written: a bad archive is one line, exit 2, and nothing
touched; running it twice, or on a fresh clone, leaves ``git status`` clean. Folders without
``runs.csv`` and ``summary.md`` (``bench/``, the rollouts) are never read or written.
"""

from __future__ import annotations

import io
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd

from dpnlab.commands import claims as claims_cmd
from dpnlab.commands import report
from dpnlab.errors import ConfigError
from dpnlab.reporting import results_page
from dpnlab.reporting.aggregate import summarize
from dpnlab.store import archive, archive_read

USAGE = "dpnlab results [root=docs/results] [readme=README.md | readme=none] [since=<git revision>]"
CLAIMS = "claims"                          # root's folder of the claims (never a preset)
CLAIMS_FILES = ("claims.csv", "claims.md")  # what of `dpnlab claims`' output is published
PAGE = "README.md"


class Failed(Exception):
    """A command run inside the rebuild failed and said why: exit with its code, nothing more."""


def parse_args(argv: list[str]) -> tuple[Path, Path | None, str | None]:
    """(root, readme or None, since or None); a ConfigError naming the key for bad input."""
    values = {"root": "docs/results", "readme": "README.md", "since": ""}
    for arg in argv:
        key, eq, value = arg.partition("=")
        if not eq or key not in values:
            raise ConfigError(f"results: unknown argument {arg!r} (usage: {USAGE})")
        if not value:
            raise ConfigError(f"{key}: empty")
        if key == "since" and (value.startswith("-") or not re.fullmatch(r"[\w./~^-]+", value)):
            raise ConfigError(f"since: {value!r} is not a git revision")
        values[key] = value
    root = Path(values["root"])
    if not root.is_dir():
        raise ConfigError(f"root: no folder {root}")
    readme = None if values["readme"].lower() == "none" else Path(values["readme"])
    if readme is not None and not readme.is_file():
        raise ConfigError(f"readme: no file {readme} (readme=none leaves the README alone)")
    return root, readme, values["since"] or None


def folders(root: Path) -> tuple[list[Path], list[str]]:
    """(folders holding an archive, names of folders holding a report but no archive)."""
    subs = sorted(p for p in root.iterdir() if p.is_dir() and p.name != CLAIMS)
    held = [p for p in subs if (p / archive_read.RUNS).exists() or (p / archive_read.METRICS).exists()]
    stale = [p.name for p in subs if p not in held and (p / "summary.md").exists()]
    return held, stale


def old_claims(root: Path, rev: str = "HEAD") -> bytes | None:
    """The claims table this rebuild replaces (its change-log's "old"): the committed one (git's
    HEAD) where ``root`` is in a checkout that has it, else the file about to be overwritten. Why
    the committed one: rebuilding twice before a commit then logs the same changes twice (the
    page stays byte-identical), and the log says what a commit of the rebuild changes."""
    path = (root / CLAIMS / "claims.csv").resolve()
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=root, capture_output=True, text=True,
                             timeout=10)
        if top.returncode == 0:
            rel = path.relative_to(Path(top.stdout.strip()).resolve()).as_posix()
            shown = subprocess.run(["git", "show", f"{rev}:{rel}"], cwd=root, capture_output=True, timeout=10)
            if shown.returncode == 0:
                return shown.stdout
            if rev != "HEAD":
                raise ConfigError(f"since: no claims table at {rev}:{rel} ({shown.stderr.decode().strip()[:120]})")
    except (OSError, subprocess.SubprocessError, ValueError):
        pass
    return path.read_bytes() if path.is_file() else None


def _table(text: bytes | None) -> pd.DataFrame | None:
    try:
        return None if text is None else pd.read_csv(io.BytesIO(text), dtype=str, keep_default_na=False)
    except ValueError:
        return None


def rebuild_report(folder: Path, uri: str, out: Path) -> results_page.Rebuilt:
    """One preset's report, as ``dpnlab report`` makes it, into ``out`` (the figures, summary,
    archive; no report run is logged: the store is thrown away)."""
    args = results_page.report_args(folder.name)
    opts = report.parse_args([*args, f"tracking.uri={uri}"])
    client, runs, metrics, warnings = report.collect(opts)
    runs_id, metrics_id = by_identity(runs, metrics)
    summary = summarize(runs_id, metrics_id, opts.report.threshold)
    report.write(out, runs_id, metrics_id, summary, opts, warnings)
    archive.write(out, client, runs)              # reads the store: its own run ids
    return results_page.Rebuilt(folder.name, runs_id, metrics_id, summary, args)


def by_identity(runs: pd.DataFrame, metrics: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Both tables keyed by each run's identity (the id it was imported from,
    ``tags.dpnlab.source_run``), not by the id the temporary store gave it: the seeds of a group
    are then taken in the same order on every rebuild, so a mean over three or more of them
    comes out the same to the last bit (float addition is not associative)."""
    ident = archive.identities(runs)
    metrics = metrics.assign(run_id=metrics["run_id"].map(ident))
    metrics = metrics.sort_values(["run_id", "key", "step", "timestamp"], kind="stable").reset_index(drop=True)
    return runs.assign(run_id=runs["run_id"].map(ident)), metrics


def _publish(stage: Path, root: Path) -> list[Path]:
    """Copy every staged file over its place under ``root``, writing only those that change."""
    changed = []
    for src in sorted(p for p in stage.rglob("*") if p.is_file()):
        dst = root / src.relative_to(stage)
        if not dst.is_file() or dst.read_bytes() != src.read_bytes():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
            changed.append(dst)
    return changed


def build(root: Path, readme: Path | None, tmp: Path, since: str | None = None) -> list[Path]:
    """Everything into ``tmp/stage`` (the store in ``tmp``), then published; the files changed.
    ``since``: a git revision whose claims table the change-log compares with (default: the
    committed one, HEAD; a rebuild that changes no row then keeps the last log)."""
    held, stale = folders(root)
    readme_text = readme.read_text() if readme is not None else None
    if readme is not None and readme_text is not None:
        try:
            results_page.replace_block(readme_text, "", readme)     # the markers are there: checked first
        except ValueError as err:
            raise ConfigError(str(err)) from None
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    archive.import_dirs(uri, held)                # reads and checks every archive before the store
    stage = tmp / "stage"
    built = {}
    for folder in held:
        experiments = pd.read_csv(folder / archive_read.RUNS, dtype=str, usecols=["experiment"])["experiment"]
        if folder.name not in set(experiments):
            raise ConfigError(f"results: {folder / archive_read.RUNS} holds no run of the experiment {folder.name!r} "
                              "(a folder of root is named after its preset)")
        built[folder.name] = rebuild_report(folder, uri, stage / folder.name)
    code = claims_cmd.main([f"tracking.uri={uri}", f"report.out={tmp / 'claims'}"])
    if code:
        raise Failed(code)                        # dpnlab claims has printed its one line
    (stage / CLAIMS).mkdir(parents=True)
    for name in CLAIMS_FILES:
        shutil.copyfile(tmp / "claims" / name, stage / CLAIMS / name)
    new = pd.read_csv(stage / CLAIMS / "claims.csv", dtype=str, keep_default_na=False)
    old = old_claims(root, since or "HEAD")
    old_page = (root / PAGE).read_text() if (root / PAGE).is_file() else None
    # no claim changed: the log of the last rebuild that changed one stays (a rerun changes no byte)
    same = since is None and old == (stage / CLAIMS / "claims.csv").read_bytes()
    log = results_page.kept_changes(old_page) if same else None
    log = log if log is not None else results_page.changes(_table(old), new)
    if since is not None:
        log = f"Against the claims table committed at `{since}`: " + log
    (stage / PAGE).write_text(results_page.page(built, new, log, stale))
    changed = _publish(stage, root)
    if readme is not None and readme_text is not None:
        block = results_page.readme_block(new, results_page.link(root / PAGE, readme))
        text = results_page.replace_block(readme_text, block, readme)
        if text != readme_text:
            readme.write_text(text)
            changed.append(readme)
    return changed


def main(argv: list[str]) -> int:
    try:
        root, readme, since = parse_args(argv)
        with tempfile.TemporaryDirectory(prefix="dpnlab-results-") as tmp:
            changed = build(root, readme, Path(tmp), since)
    except ConfigError as err:
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    except Failed as err:
        return int(err.args[0])
    print(f"results: {len(changed)} file(s) changed under {root}" + (f" and {readme}" if readme else ""))
    for path in changed:
        print(f"  {path}")
    return 0
