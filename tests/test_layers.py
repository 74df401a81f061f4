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


# ---------------------------------------------------------------------------------- no re-exports
FIRST_PARTY = {"dpnlab": ROOT / "dpnlab", "dpnlab_tasks": ROOT / "tasks"}


def _module_file(module: str) -> Path | None:
    """The source file of a first-party module (a package's ``__init__.py``), or None."""
    root, *rest = module.split(".")
    if root not in FIRST_PARTY:
        return None
    base = FIRST_PARTY[root].joinpath(*rest)
    for path in (base / "__init__.py", base.with_suffix(".py")):
        if path.is_file():
            return path
    return None


def _module_name(path: Path) -> str:
    for root, folder in FIRST_PARTY.items():
        if folder in path.parents:
            parts = [root, *path.relative_to(folder).with_suffix("").parts]
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    return path.stem


def _imported_from(node: ast.ImportFrom, path: Path) -> str:
    """The absolute name of the module a ``from ... import`` reads (relative ones resolved)."""
    if not node.level:
        return node.module or ""
    package = _module_name(path).split(".")
    package = package if path.name == "__init__.py" else package[:-1]
    base = package[:len(package) - node.level + 1]
    return ".".join([*base, node.module] if node.module else base)


def _top_level(body: list[ast.stmt]):
    """The statements a module runs at import: its top level, into if/try/with/for blocks."""
    for node in body:
        yield node
        if isinstance(node, (ast.If, ast.Try, ast.With, ast.For)):
            for block in (node.body, node.orelse if hasattr(node, "orelse") else [],
                          getattr(node, "finalbody", []), *(h.body for h in getattr(node, "handlers", []))):
                yield from _top_level(block)


_NAMES: dict[Path, tuple[set[str], set[str]]] = {}


def _names(path: Path) -> tuple[set[str], set[str]]:
    """(the names ``path`` defines at its top level, those it only takes from another module
    with ``from ... import``)."""
    if path not in _NAMES:
        defined, taken = set(), set()
        for node in _top_level(ast.parse(path.read_text(), str(path)).body):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                defined.add(node.name)
            elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign, ast.For, ast.With)):
                targets = (node.targets if isinstance(node, ast.Assign) else
                           [i.optional_vars for i in node.items if i.optional_vars] if isinstance(node, ast.With)
                           else [node.target])
                defined |= {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
            elif isinstance(node, ast.ImportFrom):
                taken |= {a.asname or a.name for a in node.names}
        _NAMES[path] = (defined, taken - defined)
    return _NAMES[path]


def reexports_used() -> list[str]:
    """Every place that takes a name from a first-party module which only imports it there:
    ``from M import X``, or ``m.X`` for a module ``m`` imported as a whole."""
    found = []
    for folder in ("dpnlab", "tasks", "tests", "bench"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            aliases: dict[str, str] = {}   # a local name -> the first-party module it is bound to
            uses: list[tuple[int, str, str]] = []
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    for a in node.names:
                        if _module_file(a.name):
                            aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
                elif isinstance(node, ast.ImportFrom):
                    module = _imported_from(node, path)
                    for a in node.names:
                        if _module_file(f"{module}.{a.name}"):
                            aliases[a.asname or a.name] = f"{module}.{a.name}"
                        elif _module_file(module):
                            uses.append((node.lineno, module, a.name))
            for node in ast.walk(tree):
                if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Load):
                    chain, inner = [node.attr], node.value
                    while isinstance(inner, ast.Attribute):
                        chain, inner = [inner.attr, *chain], inner.value
                    if not isinstance(inner, ast.Name) or inner.id not in aliases:
                        continue
                    module, rest = aliases[inner.id], chain
                    while rest and _module_file(f"{module}.{rest[0]}"):   # dpnlab.store.lookup.JOB
                        module, rest = f"{module}.{rest[0]}", rest[1:]
                    if rest and node.attr == rest[0] and _module_file(module):
                        uses.append((node.lineno, module, rest[0]))
            for line, module, name in uses:
                if name in _names(_module_file(module))[1]:
                    found.append(f"{path.relative_to(ROOT)}:{line} {name} from {module}")
    return found


def test_names_are_imported_from_their_owner():
    """No re-exports: a name is imported from the module that defines it, so that a reader (and
    grep) finds its definition where the import says, and moving it breaks the import loudly."""
    found = reexports_used()
    assert not found, "names taken from a module that only imports them (import them from their owner):\n" \
        + "\n".join(found)


def test_every_package_ships():
    """A package missing from ``[tool.setuptools] packages`` works in the editable install the
    tests use and is absent from a wheel: every folder with an ``__init__.py`` is listed."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = set()
    for top, name in (("dpnlab", "dpnlab"), ("tasks", "dpnlab_tasks")):
        for init in (ROOT / top).rglob("__init__.py"):
            found.add(".".join((name, *init.parent.relative_to(ROOT / top).parts)))
    assert found - listed == set(), f"pyproject.toml [tool.setuptools] packages lacks {sorted(found - listed)}"
