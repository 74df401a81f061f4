"""Scale-out on existing engines: parallel jobs on one sqlite store
(joblib), Slurm through hydra-submitit-launcher (its local executor here, and a fake
``sbatch``/``srun`` for the Slurm executor itself), a shared MLflow tracking server.

Every CLI call runs in a temporary cwd (its default store is ``<cwd>/runs/mlflow.db``) or
with an explicit ``tracking.uri``: nothing touches the repository's ``runs/``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

# The per-iteration metrics of DESIGN.md ("MLflow metric names").
METRICS = ["train/avg_reward", "eval/avg_reward", "bellman_error", "loss", "policy_kl", "entropy",
           "time/env_s", "time/update_s"]
SMOKE_STEPS = [10, 20]   # experiment=smoke: 2 iterations x (2 episodes x 5 steps); step = samples so far


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"COLUMNS": "200", "NO_COLOR": "1", "PYTHONWARNINGS": "ignore", "HYDRA_FULL_ERROR": "1"})
    env.pop("MLFLOW_TRACKING_URI", None)
    env.update(extra)
    return env


def _dpnlab() -> list[str]:
    script = Path(sys.executable).parent / "dpnlab"
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from dpnlab.cli import main; sys.exit(main())"]


def dpnlab(args: list[str], cwd: Path, timeout: float = 400, env: dict | None = None) -> subprocess.CompletedProcess:
    p = subprocess.run([*_dpnlab(), *args], cwd=cwd, env=env or _env(), capture_output=True, text=True,
                       timeout=timeout)
    print(f"$ dpnlab {' '.join(args)}  -> {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def check_runs(client: MlflowClient, experiment: str, n: int, seeds: list[int]) -> list:
    """n FINISHED runs in ``experiment``, each with every metric at every step exactly once."""
    exp = client.get_experiment_by_name(experiment)
    assert exp is not None, f"no experiment {experiment!r}"
    runs = client.search_runs([exp.experiment_id], max_results=100)
    parents = [r for r in runs if r.data.tags.get("dpnlab.kind") == "sweep"]   # a sweep's own run (its parent)
    runs = [r for r in runs if r not in parents]
    assert len(runs) == n, [r.info.run_name for r in runs]
    assert {r.data.tags.get("mlflow.parentRunId") for r in runs} == ({parents[0].info.run_id} if parents else {None})
    assert sorted(int(r.data.params["seed"]) for r in runs) == seeds
    for r in runs:
        assert r.info.status == "FINISHED", (r.info.run_name, r.info.status)
        assert r.data.tags.get("status") == "finished"
        for key in METRICS:
            steps = sorted(m.step for m in client.get_metric_history(r.info.run_id, key))
            assert steps == SMOKE_STEPS, (r.info.run_name, key, steps)
    return runs


def sweep_table(stdout: str) -> list[dict[str, str]]:
    """The rows of the sweep summary table (rich box drawing), as dicts keyed by its header."""
    lines = stdout[stdout.index("sweep summary"):].splitlines()
    header = next([c.strip() for c in ln.split("┃")[1:-1]] for ln in lines if ln.startswith("┃"))
    return [dict(zip(header, (c.strip() for c in ln.split("│")[1:-1]))) for ln in lines
            if ln.startswith("│")]


def table_status(stdout: str) -> dict[int, str]:
    """seed -> status, from the sweep summary table."""
    return {int(r["seed"]): r["status"] for r in sweep_table(stdout)}


def summaries(sweep_root: Path) -> list[dict]:
    return [json.loads(f.read_text()) for f in sorted(sweep_root.glob("*/*/*/summary.json"))]


# ------------------------------------------------------------------------------ joblib, 4 at once
@pytest.mark.slow
def test_joblib_sweep_four_parallel_jobs_one_sqlite_store(tmp_path: Path):
    """A fresh store and 4 jobs at once: the schema-creation race and writer contention."""
    t0 = time.monotonic()
    p = dpnlab(["sweep", "experiment=smoke", "seed=0,1,2,3", "hydra/launcher=joblib",
                "hydra.launcher.n_jobs=4", "threads=1"], tmp_path)
    print(f"joblib sweep: {time.monotonic() - t0:.1f}s")
    assert p.returncode == 0
    assert "locked" not in p.stdout + p.stderr
    client = MlflowClient(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    check_runs(client, "smoke", 4, [0, 1, 2, 3])
    assert table_status(p.stdout) == {0: "finished", 1: "finished", 2: "finished", 3: "finished"}
    assert [s["status"] for s in summaries(tmp_path / "runs" / "sweeps")] == ["finished"] * 4


# ------------------------------------------------------------------------------ submitit (local)
def test_submitit_local_sweep(tmp_path: Path):
    """`hydra/launcher=submitit_local`: submitit pickles the job and runs it in its own
    process; each job still writes summary.json and the sweep table lists both jobs.
    `threads=${hydra:launcher.cpus_per_task}` (docs/scale-out.md's advice) must resolve in the job."""
    t0 = time.monotonic()
    p = dpnlab(["sweep", "experiment=smoke", "seed=0,1", "hydra/launcher=submitit_local",
                "hydra.launcher.timeout_min=10", "hydra.launcher.cpus_per_task=1",
                "threads=${hydra:launcher.cpus_per_task}"], tmp_path)
    print(f"submitit_local sweep: {time.monotonic() - t0:.1f}s")
    assert p.returncode == 0
    client = MlflowClient(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    runs = check_runs(client, "smoke", 2, [0, 1])
    assert {r.data.params["threads"] for r in runs} == {"1"}
    assert table_status(p.stdout) == {0: "finished", 1: "finished"}
    sweep_dirs = list((tmp_path / "runs" / "sweeps").glob("*/*"))
    assert len(sweep_dirs) == 1
    logs = list(sweep_dirs[0].glob(".submitit/*/*_log.out"))
    assert len(logs) == 2, "submitit writes each job's stdout under <sweep dir>/.submitit/<job id>/"
    assert {s["run_id"] for s in summaries(tmp_path / "runs" / "sweeps")} == {r.info.run_id for r in runs}


# ------------------------------------------------------------------------------ the Slurm preset
def test_slurm_preset_composes(tmp_path: Path):
    p = dpnlab(["train", "experiment=smoke", "hydra/launcher=slurm", "hydra.launcher.partition=cpu",
                "hydra.launcher.cpus_per_task=4", "threads=${hydra:launcher.cpus_per_task}",
                "--cfg", "all", "--resolve"], tmp_path, timeout=120)
    assert p.returncode == 0
    out = p.stdout
    assert "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher" in out
    for line in ("partition: cpu", "cpus_per_task: 4", "timeout_min: 240", "mem_gb: 8", "threads: 4"):
        assert f"\n{line}" in out.replace("  ", "") or line in out, line
    assert not (tmp_path / "runs" / "mlflow.db").exists()


FAKE_SBATCH = r'''#!/usr/bin/env python3
"""A stand-in for Slurm's sbatch on a machine without Slurm: records the script, then runs
every array task of it in the background with the environment Slurm would give it."""
import os, re, subprocess, sys
script = sys.argv[-1]
text = open(script).read()
log = os.environ["FAKE_SLURM_LOG"]
with open(log, "a") as f:
    f.write(text + "\n#----\n")
m = re.search(r"#SBATCH --array=(\d+)-(\d+)", text)
lo, hi = (int(m.group(1)), int(m.group(2))) if m else (0, 0)
job = "4242"
for i in range(lo, hi + 1):
    env = dict(os.environ, SLURM_JOB_ID=str(4300 + i), SLURM_ARRAY_JOB_ID=job, SLURM_ARRAY_TASK_ID=str(i),
               SLURM_NTASKS="1", SLURM_PROCID="0", SLURM_LOCALID="0", SLURM_NODEID="0",
               SLURM_JOB_NUM_NODES="1", SLURM_JOB_NODELIST="localhost")
    subprocess.Popen(["bash", script], env=env, start_new_session=True,
                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
print(f"Submitted batch job {job}")
'''

FAKE_SRUN = r'''#!/usr/bin/env bash
# srun [--unbuffered] [--output F] [--error F] cmd...  ->  cmd > F 2> F (one task, this node)
out=/dev/null; err=/dev/null
while [[ $# -gt 0 && "$1" == --* ]]; do
  case "$1" in
    --output) out="$2"; shift 2;;
    --error) err="$2"; shift 2;;
    *) shift;;
  esac
done
j="${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
out="${out//%j/$SLURM_JOB_ID}"; out="${out//%A/$SLURM_ARRAY_JOB_ID}"; out="${out//%a/$SLURM_ARRAY_TASK_ID}"
err="${err//%j/$SLURM_JOB_ID}"; err="${err//%A/$SLURM_ARRAY_JOB_ID}"; err="${err//%a/$SLURM_ARRAY_TASK_ID}"
mkdir -p "$(dirname "$out")"
exec "$@" > "$out" 2> "$err"
'''

FAKE_SACCT = r'''#!/usr/bin/env bash
# no accounting: an empty answer (submitit then waits for the result pickles)
echo "JobID|State|NodeList"
'''


@pytest.mark.slow
def test_submitit_slurm_executor_with_fake_sbatch(tmp_path: Path):
    """The real `hydra/launcher=slurm` (submitit's Slurm executor) against stand-ins for
    sbatch/srun/sacct: the sbatch script carries the preset's resources, the array's tasks
    run the jobs, and the sweep table and MLflow see them."""
    bin_dir = tmp_path / "fakebin"
    bin_dir.mkdir()
    for name, text in (("sbatch", FAKE_SBATCH), ("srun", FAKE_SRUN), ("sacct", FAKE_SACCT)):
        f = bin_dir / name
        f.write_text(text)
        f.chmod(f.stat().st_mode | stat.S_IEXEC)
    for cmd in ("scancel", "squeue", "sinfo"):
        (bin_dir / cmd).write_text("#!/bin/sh\nexit 0\n")
        (bin_dir / cmd).chmod(0o755)
    work = tmp_path / "work"
    work.mkdir()
    log = tmp_path / "sbatch.log"
    env = _env(PATH=f"{bin_dir}:{os.environ['PATH']}", FAKE_SLURM_LOG=str(log))
    p = dpnlab(["sweep", "experiment=smoke", "seed=0,1", "hydra/launcher=slurm", "hydra.launcher.partition=cpu",
                "hydra.launcher.cpus_per_task=1", "hydra.launcher.timeout_min=30",
                "threads=${hydra:launcher.cpus_per_task}"], work, env=env)
    assert p.returncode == 0
    script = log.read_text()
    for flag in ("#SBATCH --partition=cpu", "#SBATCH --cpus-per-task=1", "#SBATCH --time=30",
                 "#SBATCH --mem=8GB", "#SBATCH --array=0-1%2", "#SBATCH --job-name=sweep"):
        assert flag in script, (flag, script)
    client = MlflowClient(f"sqlite:///{work / 'runs' / 'mlflow.db'}")
    runs = check_runs(client, "smoke", 2, [0, 1])
    assert {r.data.params["threads"] for r in runs} == {"1"}
    assert table_status(p.stdout) == {0: "finished", 1: "finished"}


# ------------------------------------------------------------------------------ tracking server
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def mlflow_server(tmp_path: Path):
    """`mlflow server` on 127.0.0.1 (one worker, job execution off), proxying artifacts
    (`--artifacts-destination`: clients upload through the server, no shared filesystem)."""
    mlflow_bin = Path(sys.executable).parent / "mlflow"
    cmd = [str(mlflow_bin) if mlflow_bin.is_file() else shutil.which("mlflow") or "mlflow"]
    port = _free_port()
    root = tmp_path / "server"
    root.mkdir()
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [*cmd, "server", "--host", "127.0.0.1", "--port", str(port),
         "--backend-store-uri", f"sqlite:///{root / 'srv.db'}", "--artifacts-destination", str(root / "art"),
         "--workers", "1"],
        cwd=root, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        env=_env(MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false"))
    url = f"http://127.0.0.1:{port}"

    def stop() -> None:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)    # the server and its uvicorn worker
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
        log.close()

    try:
        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None:
                log = (root / "server.log").read_text()[-3000:]
                raise RuntimeError(f"mlflow server exited {proc.returncode}:\n{log}")
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                log = (root / "server.log").read_text()[-3000:]
                raise RuntimeError(f"mlflow server not healthy after 120 s:\n{log}")
            time.sleep(0.5)
        yield {"url": url, "root": root, "proc": proc}
    finally:
        stop()


def test_train_through_tracking_server(mlflow_server, tmp_path: Path):
    url, root = mlflow_server["url"], mlflow_server["root"]
    work = tmp_path / "work"
    work.mkdir()
    t0 = time.monotonic()
    p = dpnlab(["train", "experiment=smoke", "threads=1", f"tracking.uri={url}"], work)
    print(f"train through the server: {time.monotonic() - t0:.1f}s")
    assert p.returncode == 0
    assert not (work / "runs" / "mlflow.db").exists(), "the run must go to the server, not the embedded store"
    assert not (work / "runs" / "artifacts").exists()

    client = MlflowClient(url)
    runs = check_runs(client, "smoke", 1, [0])
    run = runs[0]
    assert run.info.artifact_uri.startswith("mlflow-artifacts:"), run.info.artifact_uri   # proxied by the server
    top = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {".hydra", "checkpoints"} <= top, top
    hydra_files = {Path(a.path).name for a in client.list_artifacts(run.info.run_id, ".hydra")}
    assert {"config.yaml", "overrides.yaml", "hydra.yaml"} <= hydra_files
    ckpts = client.list_artifacts(run.info.run_id, "checkpoints")
    assert ckpts and ckpts[0].file_size > 0
    # the bytes live on the server's side, and come back through it
    assert list((root / "art").rglob("checkpoint.pt"))
    got = Path(client.download_artifacts(run.info.run_id, ".hydra/config.yaml", str(tmp_path)))
    assert "smoke" in got.read_text()
