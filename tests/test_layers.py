"""The layering: the import-linter contracts in pyproject.toml hold, no dpnlab module is
imported inside a function (the one late import is cli.py's dispatch, through importlib), and
docs/design.md lists the layers the contract declares."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"   # the page that holds the layers block
START, END = "<!-- layers: checked against pyproject.toml by tests/test_layers.py -->", "<!-- /layers -->"


def contracts() -> dict[str, dict]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return {c["id"]: c for c in data["tool"]["importlinter"]["contracts"]}


def short(layer: str, prefix: str) -> str:
    return " | ".join(m.strip().removeprefix(prefix) for m in re.split(r"[|:]", layer))


def test_contracts_kept():
    exe = Path(sys.executable).with_name("lint-imports")
    exe = str(exe) if exe.exists() else shutil.which("lint-imports")
    if exe is None:
        pytest.skip("import-linter is not installed (pip install -e '.[dev]')")
    out = subprocess.run([exe, "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert f"{len(contracts())} kept, 0 broken" in out.stdout


def test_no_function_local_imports_of_dpnlab():
    """Modules import dpnlab at the top; a late import hides an import circle from a reader."""
    found = []
    for path in sorted([*(ROOT / "dpnlab").rglob("*.py"), *(ROOT / "tasks").rglob("*.py")]):
        tree = ast.parse(path.read_text(), str(path))
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom):
                    names = [node.module or ""] if not node.level else ["." + (node.module or "")]
                elif isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                else:
                    continue
                if any(n.startswith((".", "dpnlab")) for n in names):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} {fn.name}: {', '.join(names)}")
    assert not found, "imports of dpnlab inside functions:\n" + "\n".join(found)


def design_layers() -> list[tuple[str, str]]:
    text = DESIGN.read_text()
    assert START in text and END in text, "docs/design.md lost its layers block"
    block = text.split(START, 1)[1].split(END, 1)[0].strip().strip("`").strip()
    entries: list[tuple[str, str]] = []
    for line in block.splitlines():
        if not line.strip():
            continue
        if line[0].isspace():    # a layer's description on its own line
            entries[-1] = (entries[-1][0], (entries[-1][1] + " " + line.strip()).strip())
            continue
        parts = re.split(r"\s{2,}", line.strip(), maxsplit=1)
        entries.append((parts[0], parts[1] if len(parts) > 1 else ""))
    return entries


def test_design_page_lists_the_layers_of_the_contract():
    layers = [short(layer, "dpnlab.") for layer in contracts()["layers"]["layers"]]
    listed = design_layers()
    assert [layer for layer, _ in listed] == layers, (
        "docs/design.md lists other layers than pyproject.toml's contract; it should read, highest first:\n"
        + "\n".join(layers))
    described = dict(listed)
    packages = [c for c in contracts().values()
                if c["type"] == "layers" and c["id"] != "layers" and c["id"] in described]
    assert {c["id"] for c in packages} >= {"commands", "jobs", "store", "seeds", "reporting", "pictures"}
    for contract in packages:
        ladder = [short(layer, f"dpnlab.{contract['id']}.") for layer in contract["layers"]]
        assert [part.strip() for part in described[contract["id"]].split(">")] == ladder, (
            f"docs/design.md: the {contract['id']} line should read " + "  >  ".join(ladder))

if __name__ == "__main__":   # the layers as docs/design.md's block lists them
    print("\n".join(short(layer, "dpnlab.") for layer in contracts()["layers"]["layers"]))
