"""Shared helpers: run the ``dpnlab`` CLI in a subprocess, inspect an MLflow sqlite store.

Every CLI call runs with ``cwd`` set to a temporary folder, so its default store
(``<cwd>/runs/mlflow.db``), Hydra output dirs and demo cache never touch the repository.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# The schema template of fresh MLflow stores (dpnlab.store.sqlite_store.schema_template): one per test
# session's machine, shared by the xdist workers and the CLI subprocesses, never the user's ~/.cache.
os.environ.setdefault("DPNLAB_CACHE_DIR", str(Path(tempfile.gettempdir()) / f"dpnlab-test-cache-{os.getuid()}"))


def cli_env() -> dict[str, str]:
    env = dict(os.environ)
    env.update({"COLUMNS": "200", "NO_COLOR": "1", "PYTHONWARNINGS": "ignore", "HYDRA_FULL_ERROR": "0"})
    env.pop("MLFLOW_TRACKING_URI", None)
    return env


def dpnlab_command() -> list[str]:
    """The installed console script beside this interpreter (what a user types), else an
    equivalent ``python -c`` (not ``-m dpnlab.cli``: that would load the CLI module twice,
    once as ``__main__`` and once for Hydra's callback ``dpnlab.commands.sweep.SweepSummary``)."""
    script = Path(sys.executable).parent / "dpnlab"
    if script.is_file():
        return [str(script)]
    found = shutil.which("dpnlab")
    if found:
        return [found]
    return [sys.executable, "-c", "import sys; from dpnlab.cli import main; sys.exit(main())"]


def run_cli(args: list[str], cwd: Path, timeout: float = 300,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``dpnlab <args>`` as a user runs it, in ``cwd`` (``env``: variables added to :func:`cli_env`)."""
    return subprocess.run([*dpnlab_command(), *map(str, args)], cwd=cwd, env=cli_env() | (env or {}),
                          capture_output=True, text=True, timeout=timeout)


def run_count(db: Path) -> int:
    """Runs in an MLflow sqlite store, read with sqlite3 (no MLflow import, no migration).

    0 when the file does not exist or has no ``runs`` table yet.
    """
    if not Path(db).is_file():
        return 0
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        has = con.execute("select count(*) from sqlite_master where type='table' and name='runs'").fetchone()[0]
        return int(con.execute("select count(*) from runs").fetchone()[0]) if has else 0
    finally:
        con.close()


def error_lines(stderr: str) -> list[str]:
    """The non-blank lines of ``stderr``."""
    return [ln for ln in stderr.splitlines() if ln.strip()]


def wait_healthy(proc, base: str, seconds: float, poll: float = 0.5) -> None:
    """Wait until the MLflow server of ``proc`` answers ``/health`` at ``base`` (fail if it exits)."""
    import time
    import urllib.request
    deadline = time.monotonic() + seconds
    while True:
        try:
            with urllib.request.urlopen(f"{base}/health", timeout=5) as r:
                assert r.status == 200
                return
        except OSError:
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, f"the server at {base} did not come up"
            time.sleep(poll)


@pytest.fixture
def one_thread():
    """torch on one thread for the test: the cores are shared with experiments, and one thread
    makes the kernels' choices repeatable (float-tolerance comparisons of two code paths)."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
