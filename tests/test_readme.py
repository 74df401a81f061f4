"""The README stays a page a newcomer reads in ten minutes: at most 15 KB, every page it links
exists (and every #anchor is a heading there), every preset of conf/experiment/ has its row, and
resuming a run is one link away. The details live in docs/: a link that points nowhere, or a
preset added without a row, is how such a page drifts."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
LIMIT = 15 * 1024   # bytes
LINK = re.compile(r"\]\(([^)\s]+)\)")


def local_links(text: str) -> list[str]:
    """The link targets of a markdown text that point into the repository (no scheme)."""
    return [t for t in LINK.findall(text) if not re.match(r"[a-z]+:", t)]


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    return {slug(m) for m in re.findall(r"^#{1,6} (.+)$", page.read_text(), re.M)}


def test_the_readme_is_at_most_15_kb():
    size = len(README.read_bytes())
    assert size <= LIMIT, f"README.md is {size} bytes, over {LIMIT}: move a section to a docs/ page"


def test_every_page_and_anchor_the_readme_links_exists():
    text = README.read_text()
    targets = local_links(text)
    assert any(t.startswith("docs/") and t.endswith(".md") for t in targets)
    missing, bad_anchor = [], []
    for target in targets:
        path, _, anchor = target.partition("#")
        page = ROOT / path
        if not page.exists():
            missing.append(target)
        elif anchor and page.suffix == ".md" and anchor not in anchors(page):
            bad_anchor.append(target)
    assert not missing, f"README.md links files that do not exist: {missing}"
    assert not bad_anchor, f"README.md links anchors that are no heading there: {bad_anchor}"


def test_every_docs_page_is_linked_from_the_readme():
    linked = {t.partition("#")[0] for t in local_links(README.read_text())}
    pages = {f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md")}
    assert pages - linked == set(), f"docs pages the README does not link: {sorted(pages - linked)}"


def test_every_preset_has_a_row_in_the_readme():
    text = README.read_text()
    presets = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))
    missing = [p for p in presets if f"| `{p}` |" not in text]
    assert not missing, f"presets without a row in README.md's presets table: {missing}"


def test_resuming_a_run_is_findable_from_the_readme():
    text = README.read_text()
    assert "dpnlab train resume=" in text
    assert "docs/usage.md#resume" in local_links(text)
    assert "resume" in anchors(ROOT / "docs" / "usage.md")


def test_slug_matches_githubs_anchors():
    assert slug("Seeds together (`seeds=[...]`), precision") == "seeds-together-seeds-precision"
    assert slug("Claims: verdicts computed from the store") == "claims-verdicts-computed-from-the-store"
    assert slug("Searching η with Optuna") == "searching-η-with-optuna"


SPEAKS_OF_ITSELF = re.compile(r"\b(session|issue) #?\d|(?<![\w.])/(?:root|work)/\w", re.IGNORECASE)
TEXT = {".py", ".md", ".yaml", ".yml", ".toml", ".json", ".txt", ".cfg", ".sh", ""}


def test_the_repo_speaks_of_the_project():
    """No working session, issue number or development machine's path in code, tests, configs or
    docs (generated results included): they mean nothing to a reader of the repo."""
    import subprocess
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    found = []
    for name in files:
        path = ROOT / name
        if path.suffix not in TEXT or not path.is_file() or name.startswith(("CHANGELOG",)):
            continue
        for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if SPEAKS_OF_ITSELF.search(line):
                found.append(f"{name}:{i}: {line.strip()[:120]}")
    assert not found, "\n".join(found[:40])
