"""``dpnlab ui``: the MLflow UI on 127.0.0.1 against the dpnlab store, one worker."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import urllib.request
from pathlib import Path

from conftest import cli_env, dpnlab_command, run_cli, wait_healthy


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ui_serves_the_embedded_store_on_localhost(tmp_path: Path):
    assert run_cli(["train", "experiment=smoke", "iterations=1"], cwd=tmp_path).returncode == 0
    port = free_port()
    proc = subprocess.Popen([*dpnlab_command(), "ui", "--port", str(port)], cwd=tmp_path, env=cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        base = f"http://127.0.0.1:{port}"
        wait_healthy(proc, base, 90, poll=0.5)   # minutes on a loaded 2-core machine
        req = urllib.request.Request(f"{base}/api/2.0/mlflow/experiments/search", method="POST",
                                     data=json.dumps({"max_results": 10}).encode(),
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as r:
            names = {e["name"] for e in json.load(r)["experiments"]}
        assert "smoke" in names                       # it reads <cwd>/runs/mlflow.db, not ./mlruns
        out = subprocess.run(["ss", "-ltnp"], capture_output=True, text=True).stdout
        listening = [ln for ln in out.splitlines() if f":{port} " in ln]
        if listening:                                  # ss may be missing; when present, check the address
            assert all("127.0.0.1:" in ln for ln in listening), listening
    finally:
        os.killpg(proc.pid, signal.SIGTERM)       # the server and its uvicorn worker
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
