"""Every ``dpnlab`` command line in README.md and docs/ works as written.

The lines are read from the pages themselves (fenced blocks and inline code), so a renamed key,
group or preset fails here before a reader types it. A Hydra command (train, sweep, demo) is
composed and validated exactly as the CLI does before it starts anything
(:func:`dpnlab.cli.check_overrides`: no run dir, no MLflow run); a command with its own
``key=value`` arguments is parsed by that command's parser; the fast ones (``dpnlab import``
of a committed archive, ``dpnlab claims`` on it, ``--version``) run for real in a scratch
directory. A line with a placeholder for the reader's own value (``<run dir>``, ``$SRC``,
``[target=...]``, ``...``) cannot run as written; such lines are counted, and must stay few.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from dpnlab import cli
from dpnlab.commands import import_runs, report, results, rollout

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "docs" / "results" / "README.md"]
FENCE = re.compile(r"^\s*```")
INLINE = re.compile(r"``\s?(dpnlab .+?)\s?``|`(dpnlab [^`]+)`")
PLACEHOLDER = re.compile(r"<|>|\$\w|(^|\s)\[|\.\.\.|…")
HYDRA_FLAGS = {"-m", "--multirun", "-v", "--verbose"}
BARE = {"train", "sweep", "demo", "report", "claims", "results", "ui", "--version", "--help"}   # run as they stand
#: lines the pages show as examples of bad input -> the start of the one line they must give
REFUSED = {"sweep learn.memory=4 eta=1,2": "learn.memory"}


def doc_commands() -> list[tuple[str, list[str]]]:
    """(where, argv after ``dpnlab``) for every command line on the pages."""
    found: list[tuple[str, list[str]]] = []
    for page in PAGES:
        lines = page.read_text().splitlines()
        fenced, i = False, 0
        while i < len(lines):
            line, where = lines[i], f"{page.relative_to(ROOT)}:{i + 1}"
            i += 1
            if FENCE.match(line):
                fenced = not fenced
                continue
            if fenced:
                text = line.strip().removeprefix("$ ")
                while text.endswith("\\") and i < len(lines):
                    text, i = text[:-1] + " " + lines[i].strip(), i + 1
                if text.startswith("dpnlab ") and not text.startswith(("dpnlab is", "dpnlab retries")):
                    found.append((where, shlex.split(text.split("  #")[0].split(" # ")[0])[1:]))
            else:
                found += [(where, shlex.split(a or b)[1:]) for a, b in INLINE.findall(line)
                          if not (a or b).startswith(("dpnlab is", "dpnlab retries"))]
    return found


COMMANDS = doc_commands()
#: a mention of a command by name alone (``dpnlab import`` in prose) is no command line to run
RUNNABLE = [(w, a) for w, a in COMMANDS if not PLACEHOLDER.search(" ".join(a)) and (len(a) > 1 or a[0] in BARE)]


def test_the_pages_hold_command_lines_and_few_placeholders():
    assert len(COMMANDS) >= 60, [w for w, _ in COMMANDS]
    assert len(RUNNABLE) >= 0.75 * len(COMMANDS), (
        "most documented command lines should run as written; lines with placeholders:\n"
        + "\n".join(f"{w}: dpnlab {' '.join(a)}" for w, a in COMMANDS if (w, a) not in RUNNABLE))


def _hydra_overrides(argv: list[str]) -> tuple[list[str], bool]:
    rest, multirun, skip = [], False, False
    for tok in argv:
        if skip:
            skip = False
        elif tok == "--cfg":
            skip = True
        elif tok in HYDRA_FLAGS:
            multirun |= tok in ("-m", "--multirun")
        else:
            rest.append(tok)
    return rest, multirun


@pytest.mark.parametrize("where,argv", [(w, a) for w, a in RUNNABLE if a[0] in cli.PRIMARY],
                         ids=lambda x: x if isinstance(x, str) else " ".join(x)[:60])
def test_each_documented_hydra_command_composes_and_validates(where, argv):
    """The line composes with conf/ and passes the checks a run passes before it starts."""
    overrides, multirun = _hydra_overrides(argv[1:])
    problem = cli.check_overrides(overrides, multirun=multirun or argv[0] == "sweep", config=cli.PRIMARY[argv[0]])
    refused = REFUSED.get(" ".join(argv))
    if refused:
        assert problem is not None and problem.startswith(refused), f"{where}: shown as refused, got {problem!r}"
    else:
        assert problem is None, f"{where}: dpnlab {' '.join(argv)}: {problem}"


PARSERS = {"report": report.parse_args, "claims": report.parse_args, "results": results.parse_args,
           "import": import_runs.parse_args, "rollout": rollout.parse_args,
           "gradcam": lambda a: rollout.parse_args(a, rollout.GRADCAM_KEYS)}


@pytest.mark.parametrize("where,argv", [(w, a) for w, a in RUNNABLE if a[0] in PARSERS],
                         ids=lambda x: x if isinstance(x, str) else " ".join(x)[:60])
def test_each_documented_plain_command_parses(where, argv):
    PARSERS[argv[0]](argv[1:])   # raises ConfigError naming the key on a bad one


def test_every_documented_command_is_a_command_dpnlab_has():
    known = {*cli.PRIMARY, *cli.PLAIN, "ui", "--version", "--help"}
    unknown = [f"{w}: dpnlab {' '.join(a)}" for w, a in COMMANDS if a and a[0] not in known]
    assert not unknown, "\n".join(unknown)


def test_the_documented_import_and_claims_lines_run(tmp_path, monkeypatch, capsys):
    """``dpnlab import docs/results/<preset>`` then ``dpnlab claims`` from a fresh directory, as a
    reader of docs/usage.md types them (the archives found relative to the checkout)."""
    imports = [a for _, a in RUNNABLE if a[0] == "import" and not any("=" in t for t in a)]
    assert imports, "the pages no longer show dpnlab import of a committed archive"
    (tmp_path / "docs").symlink_to(ROOT / "docs")
    monkeypatch.chdir(tmp_path)
    from dpnlab.commands import claims
    assert import_runs.main(imports[0][1:]) == 0
    assert claims.main(["report.out=runs/claims/mine"]) == 0
    out = capsys.readouterr()
    assert (tmp_path / "runs" / "claims" / "mine" / "claims.md").is_file(), out.out[-2000:] + out.err[-2000:]


def test_dpnlab_version_runs(capsys):
    assert cli.main(["--version"]) == 0
    assert re.fullmatch(r"dpnlab \S+\n", capsys.readouterr().out)
