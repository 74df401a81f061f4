"""Runs that share a start, stops before a run's first checkpoint, a full disk.

Concurrent ``dpnlab train`` in one directory within one second each get a run dir of their own
and all finish; a single run stopped (SIGTERM or kill -9) anywhere from the making of its MLflow
run on is resumed in that same run; a disk without room for a checkpoint ends the run FAILED in
one line, its last complete checkpoint kept and nothing partial beside it.

Each test works in its own temporary directory (its own ``runs/`` store).
"""

from __future__ import annotations

import errno
import fcntl
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import cli_env, dpnlab_command, error_lines
from mlflow.tracking import MlflowClient
from test_cli import run_inproc

SMOKE = ["experiment=smoke", "threads=1"]
STEPS = [10, 20]            # smoke: 2 iterations of 2 episodes × 5 steps


def client(cwd: Path) -> MlflowClient:
    return MlflowClient(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")


def all_runs(cwd: Path) -> list:
    c = client(cwd)
    return c.search_runs([e.experiment_id for e in c.search_experiments()])


def steps(cwd: Path, run_id: str) -> list[int]:
    return sorted(m.step for m in client(cwd).get_metric_history(run_id, "train/avg_reward"))


def new_store(cwd: Path) -> None:
    """The store made beforehand: MLflow's migration lines of a fresh store stay off stderr."""
    from dpnlab.store.tracking import open_store
    open_store(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")


# ------------------------------------------------------------------------------ 1. one second, several runs
FROZEN_CLOCK = '''
import datetime as _dt, os
import hydra.core.utils as _hydra_utils

class _Frozen(_dt.datetime):   # Hydra's ${now:} at one instant: every dpnlab started now names the same second
    @classmethod
    def now(cls, tz=None):
        return cls.fromisoformat(os.environ["DPNLAB_TEST_NOW"])

_hydra_utils.datetime = _Frozen
'''


def with_path(first: Path) -> dict[str, str]:
    """The CLI's environment with ``first`` ahead on ``PYTHONPATH``."""
    return cli_env() | {"PYTHONPATH": os.pathsep.join(p for p in [str(first), os.environ.get("PYTHONPATH")] if p)}


def start_together(cwd: Path, n: int, hooks: Path) -> list[subprocess.Popen]:
    env = with_path(hooks) | {"DPNLAB_TEST_NOW": "2031-05-04T03:02:01"}
    return [subprocess.Popen([*dpnlab_command(), "train", *SMOKE, "iterations=1"], cwd=cwd, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for _ in range(n)]


def _concurrent(tmp_path: Path, n: int, rounds: int) -> None:
    hooks = tmp_path / "hooks"
    hooks.mkdir()
    (hooks / "sitecustomize.py").write_text(FROZEN_CLOCK)
    cwd = tmp_path / "work"
    cwd.mkdir()
    new_store(cwd)
    for _ in range(rounds):
        procs = start_together(cwd, n, hooks)
        for p in procs:
            _, err = p.communicate(timeout=600)
            assert p.returncode == 0, err[-3000:]
            assert "Traceback" not in err, err[-3000:]
    runs = all_runs(cwd)
    assert len(runs) == n * rounds and {r.info.status for r in runs} == {"FINISHED"}
    dirs = {r.data.tags["out_dir"] for r in runs}
    assert len(dirs) == n * rounds                        # a dir each, all in the one frozen second
    assert all(Path(d).name.startswith("03-02-01-reacher-ddpn-s0-p") for d in dirs), dirs
    assert all((Path(d) / "checkpoint.pt").is_file() for d in dirs)


def test_two_runs_started_in_one_second_get_a_dir_each_and_both_finish(tmp_path):
    """Seen: the run dir was named to the second; the second run was refused as 'in use', and its
    clean-up deleted the shared dir under the first, which died on job.json."""
    _concurrent(tmp_path, n=2, rounds=1)


@pytest.mark.slow
def test_three_runs_started_in_one_second_twice_all_finish(tmp_path):
    _concurrent(tmp_path, n=3, rounds=2)


def test_the_clean_up_of_a_refused_run_never_removes_a_dir_a_live_run_holds(tmp_path, monkeypatch):
    from dpnlab.jobs.ending import discard_hydra_dir
    from dpnlab.rundir import LOCK
    monkeypatch.chdir(tmp_path)
    shared = tmp_path / "runs" / "hydra" / "d" / "shared"
    (shared / ".hydra").mkdir(parents=True)
    (shared / "train.log").write_text("")
    fd = os.open(shared / LOCK, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)        # the live run's lock (another open file: as another process's)
        assert discard_hydra_dir(shared, "train") is False
        assert (shared / ".hydra").is_dir()
    finally:
        os.close(fd)
    assert discard_hydra_dir(shared, "train") is True   # nobody holds it: a refused run's own dir goes
    assert not (tmp_path / "runs" / "hydra").exists()


# ------------------------------------------------------------------------------ 2. stops before the first checkpoint
STOP_AT = """
    import os, signal, sys
    from pathlib import Path
    import torch
    from dpnlab.store import tracking
    from dpnlab.jobs import tracked_run
    where, sig = sys.argv[1], getattr(signal, sys.argv[2])
    hit = lambda: os.kill(os.getpid(), sig)
    if where == "created":                # the MLflow run exists, its dir has no checkpoint yet
        real_start = tracking.Tracker.start
        def start(self, *args, **kwargs):
            run_id = real_start(self, *args, **kwargs)
            hit()
            return run_id
        tracking.Tracker.start = start
    elif where == "before-run":           # the dir's job.json written, no MLflow run made yet
        real_job = tracked_run._write_job
        def write_job(m, cfg, run_id):
            real_job(m, cfg, run_id)
            if run_id is None:
                hit()
        tracked_run._write_job = write_job
    elif where == "checkpoint-write":     # inside the first checkpoint's write: its temp file half-written
        real_save = torch.save
        def save(obj, f, *args, **kwargs):
            Path(f).write_bytes(b"partial")
            hit()
            return real_save(obj, f, *args, **kwargs)
        torch.save = save
    elif where == "metrics":              # iteration 1 checkpointed, its metrics not yet logged
        real_metrics = tracking.Tracker.log_metrics
        def log_metrics(self, metrics, step):
            if "train/avg_reward" in metrics:
                hit()
            return real_metrics(self, metrics, step)
        tracking.Tracker.log_metrics = log_metrics
    elif where == "artifacts":            # every iteration done, the artifacts not uploaded
        real_artifacts = tracked_run.log_artifacts
        def log_artifacts(*args):
            hit()
            return real_artifacts(*args)
        tracked_run.log_artifacts = log_artifacts
    from dpnlab.cli import main
    sys.exit(main(["train", "experiment=smoke", "threads=1", "hydra.run.dir=runs/r"]))
"""


def stopped_run(tmp_path: Path, where: str, sig: signal.Signals) -> tuple[int, str]:
    new_store(tmp_path)
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(STOP_AT), where, sig.name], cwd=tmp_path,
                          env=with_path(Path(__file__).parent),
                          capture_output=True, text=True, timeout=600)
    return proc.returncode, proc.stderr


STOPS = [("created", signal.SIGKILL), ("created", signal.SIGTERM), ("checkpoint-write", signal.SIGKILL),
         *[pytest.param(w, s, marks=pytest.mark.slow) for w, s in [
             ("before-run", signal.SIGKILL), ("before-run", signal.SIGTERM), ("checkpoint-write", signal.SIGTERM),
             ("metrics", signal.SIGKILL), ("metrics", signal.SIGTERM), ("artifacts", signal.SIGKILL),
             ("artifacts", signal.SIGTERM)]]]


@pytest.mark.parametrize("where, sig", STOPS, ids=lambda v: getattr(v, "name", v))
def test_a_single_run_stopped_at_each_boundary_is_resumed_in_its_own_run(tmp_path, capsys, where, sig):
    """Seen: a stop after the MLflow run existed but before the first checkpoint left a run no
    resume could continue ('no checkpoint at …'), RUNNING for good after kill -9, a temp file
    beside it. Now: SIGTERM waits for the iteration-0 checkpoint (KILLED, with the resume hint);
    after kill -9 the dir's job.json holds the config and the run is found by its dir."""
    code, err = stopped_run(tmp_path, where, sig)
    run_dir = tmp_path / "runs" / "r"
    if sig == signal.SIGKILL:
        assert code == -signal.SIGKILL, err[-3000:]
    else:
        assert code == 128 + sig, err[-3000:]
        lines = error_lines(err)
        assert lines[-1] == f"dpnlab: interrupted ({sig.name}): MLflow run {all_runs(tmp_path)[0].info.run_id} " \
                            f"marked KILLED; resume: dpnlab train resume={run_dir}", err[-3000:]
        assert [r.info.status for r in all_runs(tmp_path)] == ["KILLED"]
    before = all_runs(tmp_path)
    target = before[0].info.run_id if where == "created" and sig == signal.SIGKILL else run_dir   # both ways in
    res = run_inproc(["train", f"resume={target}"], tmp_path, capsys)
    assert res.returncode == 0, res.stderr[-3000:]
    runs = all_runs(tmp_path)
    assert len(runs) == 1 and runs[0].info.status == "FINISHED", [(r.info.run_id, r.info.status) for r in runs]
    if before:
        assert runs[0].info.run_id == before[0].info.run_id       # the same MLflow run, not a second one
    assert steps(tmp_path, runs[0].info.run_id) == STEPS
    assert runs[0].data.params["iterations"] == "2" and runs[0].data.tags["dpnlab.iterations"] == "2"
    assert not list(run_dir.glob("*.tmp")) and not list(run_dir.glob(".*.part"))


@pytest.mark.slow
def test_single_runs_stopped_at_random_moments_of_their_start_resume_to_finished(tmp_path, capsys):
    """A signal (SIGINT, SIGTERM or kill -9) at a random moment from the run's job.json on (its
    MLflow run being made, its params, its first checkpoint, the first iteration): every run
    resumes to FINISHED in the run it started, with every step logged once."""
    import random
    rng = random.Random(5)
    new_store(tmp_path)
    for k in range(6):
        sig = rng.choice([signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
        proc = subprocess.Popen([*dpnlab_command(), "train", *SMOKE, f"hydra.run.dir=runs/r{k}",
                                 f"tracking.experiment=start{k}"], cwd=tmp_path, env=cli_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 300
        while not (tmp_path / "runs" / f"r{k}" / "job.json").is_file():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
            time.sleep(0.005)
        time.sleep(rng.uniform(0.0, 1.0))
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode in (0, 128 + sig, -signal.SIGKILL), err[-2000:]
        assert "Traceback" not in err, err[-2000:]
        res = run_inproc(["train", f"resume=runs/r{k}"], tmp_path, capsys)
        assert res.returncode == 0, res.stderr[-2000:]
    runs = all_runs(tmp_path)
    assert len(runs) == 6 and {r.info.status for r in runs} == {"FINISHED"}
    assert all(steps(tmp_path, r.info.run_id) == STEPS for r in runs)


# ------------------------------------------------------------------------------ 6. a full disk
def _fill_on_save(monkeypatch, at_iteration: int, error: Exception, free: int | None = None) -> None:
    """The checkpoint of ``at_iteration`` runs out of disk half-way (a temp file half-written)."""
    import torch

    from dpnlab.jobs import tracked_run

    real = torch.save

    def save(obj, f, *args, **kwargs):
        if isinstance(obj, dict) and obj.get("loop", {}).get("iteration") == at_iteration:
            Path(f).write_bytes(b"\0" * 4096)
            if free is not None:
                monkeypatch.setattr(tracked_run, "free_bytes", lambda path: free, raising=False)
            raise error
        return real(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)


@pytest.mark.parametrize("error, free", [
    (OSError(errno.ENOSPC, "No space left on device"), None),
    # torch's zip writer: what a full disk under a checkpoint looked like (the store elsewhere)
    (RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 294272 vs 294160"), 2**20),
], ids=["ENOSPC", "unexpected-pos"])
def test_a_disk_full_under_a_checkpoint_ends_the_run_failed_in_one_line_and_it_resumes(
        tmp_path, capsys, monkeypatch, error, free):
    new_store(tmp_path)
    _fill_on_save(monkeypatch, 1, error, free)
    res = run_inproc(["train", *SMOKE, "hydra.run.dir=runs/r"], tmp_path, capsys)
    run_dir = tmp_path / "runs" / "r"
    (run,) = all_runs(tmp_path)
    lines = error_lines(res.stderr)
    assert res.returncode == 1 and len(lines) == 1, res.stderr[-3000:]
    assert lines[0].startswith(f"dpnlab: error: no space left on device for {run_dir / 'checkpoint.pt'} "
                               "(needs about "), lines
    assert " free there): its MLflow run is marked FAILED; free some space, then resume: " \
           f"dpnlab train resume={run_dir}" in lines[0], lines
    assert run.info.status == "FAILED" and run.data.tags["ended_in"] == "checkpoint"
    assert run.data.tags["error"].startswith("NoSpace: no space left on device")
    assert not list(run_dir.glob("*.tmp"))                      # nothing partial beside the checkpoint
    from dpnlab.seed_run import read_checkpoint
    assert read_checkpoint(run_dir)["loop"]["iteration"] == 0   # the last complete one, intact
    monkeypatch.undo()
    res = run_inproc(["train", f"resume={run_dir}"], tmp_path, capsys)
    assert res.returncode == 0, res.stderr[-3000:]
    (done,) = all_runs(tmp_path)
    assert done.info.status == "FINISHED" and steps(tmp_path, done.info.run_id) == STEPS


def test_a_store_whose_disk_is_full_is_one_line_and_the_run_ends(tmp_path, capsys, monkeypatch):
    """sqlite's "database or disk is full" on a metric write: the line names the store."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient as Client
    new_store(tmp_path)
    real = Client.log_batch

    def log_batch(self, run_id, metrics=(), **kwargs):
        if metrics:
            raise MlflowException("(sqlite3.OperationalError) database or disk is full")
        return real(self, run_id, metrics=metrics, **kwargs)

    monkeypatch.setattr(Client, "log_batch", log_batch)
    res = run_inproc(["train", *SMOKE, "hydra.run.dir=runs/r"], tmp_path, capsys)
    lines = error_lines(res.stderr)
    assert res.returncode == 1 and len(lines) == 1, res.stderr[-3000:]
    assert lines[0].startswith(f"dpnlab: error: no space left on device for {tmp_path / 'runs' / 'mlflow.db'} ("), lines
    (run,) = all_runs(tmp_path)
    assert run.info.status == "FAILED" and run.data.tags["ended_in"] == "metrics"


def _tmpfs(path: Path, size_mb: int) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_real_full_disk_under_the_run_and_its_store(tmp_path):
    """On a 96 MiB tmpfs (root only), the store, the run dir and the artifacts on it: a smoke
    checkpoint with Adam's moments is ≈ 53 MB (iteration 0's, before any step, a third of it),
    so two full ones do not fit. The run ends FAILED at a checkpoint (its store still had room
    to record that), one line, the last complete checkpoint intact, no temp file."""
    import sqlite3
    disk = tmp_path / "disk"
    if not _tmpfs(disk, 96):
        pytest.skip("needs root and mount -t tmpfs")
    try:
        proc = subprocess.run([*dpnlab_command(), "train", *SMOKE, "hydra.run.dir=runs/r"], cwd=disk,
                              env=cli_env(), capture_output=True, text=True, timeout=600)
        run_dir = disk / "runs" / "r"
        lines = [ln for ln in error_lines(proc.stderr) if "mlflow.store.db.utils" not in ln and "alembic" not in ln
                 and "Updating database tables" not in ln and "Creating initial" not in ln]
        assert proc.returncode == 1 and len(lines) == 1, proc.stderr[-3000:]
        assert lines[0].startswith(f"dpnlab: error: no space left on device for {run_dir / 'checkpoint.pt'}")
        assert lines[0].endswith(f"free some space, then resume: dpnlab train resume={run_dir}")
        con = sqlite3.connect(f"file:{disk / 'runs' / 'mlflow.db'}?mode=ro", uri=True)   # closed before umount
        try:
            (status,), = con.execute("select status from runs").fetchall()
            (ended,), = con.execute("select value from tags where key = 'ended_in'").fetchall()
        finally:
            con.close()
        assert (status, ended) == ("FAILED", "checkpoint")
        from dpnlab.seed_run import read_checkpoint
        assert read_checkpoint(run_dir)["loop"]["iteration"] in (0, 1)
        assert not list(run_dir.glob("*.tmp"))
    finally:
        subprocess.run(["umount", str(disk)], check=False)
