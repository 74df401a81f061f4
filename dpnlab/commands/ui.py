"""``dpnlab ui``: the MLflow UI on 127.0.0.1 against the dpnlab store."""

from __future__ import annotations

import os
import sys

from dpnlab.store.sqlite_store import sqlite_path
from dpnlab.store.tracking import default_uri, open_store, runs_root


def ui(argv: list[str]) -> int:
    """The MLflow UI on 127.0.0.1 against the dpnlab store: one worker, job execution off
    (the defaults start 4 workers and a job runner: ≈3 GB on a laptop)."""
    import argparse

    p = argparse.ArgumentParser(
        prog="dpnlab ui", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="The MLflow UI on 127.0.0.1 against <cwd>/runs/mlflow.db (one worker, job execution off).",
        epilog="The plain MLflow command works too: it opens ./mlflow.db, so run it in runs/\n"
               "  cd runs && mlflow ui     (artifacts resolve: each experiment stores its absolute artifact path)\n"
               "  cd runs && MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false mlflow ui --workers 1   (lighter)")
    p.add_argument("--port", type=int, default=5000)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--uri", default=None, help="backend store (default: the embedded sqlite store)")
    a = p.parse_args(argv)
    uri = a.uri or default_uri()
    if sqlite_path(uri) is not None:
        # create (or check) the schema under the store lock that training takes too: the server
        # would otherwise migrate a fresh file while a `dpnlab train` does ("duplicate column name")
        try:
            open_store(uri)
        except Exception as err:
            print(f"dpnlab: error: cannot open the store {uri}: {str(err).splitlines()[0]}", file=sys.stderr)
            return 2
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host", a.host,
           "--port", str(a.port), "--workers", "1", "--default-artifact-root", (runs_root() / "artifacts").as_uri()]
    print(f"MLflow UI on http://{a.host}:{a.port}  (store {uri})", flush=True)
    os.execve(sys.executable, cmd, env)   # become the server: signals reach it (and its workers) directly
