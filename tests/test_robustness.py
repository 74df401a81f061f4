"""Every way a run can end leaves it ended; what passes validation runs; concurrent
use of one run or one store; nothing a person made is lost.

Signals are sent to a real ``dpnlab train`` process in each phase (demo initialisation, an
iteration's updates, its greedy evaluation). Each phase is stretched to several seconds by the
config, the signal goes 1.5 s after the phase's first checkpoint appears, and the run's
``ended_in`` tag proves the phase was hit. Then: MLflow status KILLED, the checkpoint valid,
one line on stderr, exit 143 / 130, and a resume *from another directory* completes the run.
"""

from __future__ import annotations

import os
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_env, dpnlab_command, error_lines, run_cli, run_count
from mlflow.tracking import MlflowClient
from test_cli import assert_input_error, run_inproc

SMOKE = ["experiment=smoke", "threads=1"]
PHASES = {   # overrides that make the phase last several seconds on a loaded 2-core machine
    "initialisation": ["init=demo", "learn.init_updates=12", "learn.epochs=10"],   # ≈ 360 gradient steps
    "iteration": ["learn.epochs=100"],                                            # ≈ 300 gradient steps
    "evaluation": ["learn.eval_episodes=1000", "learn.epochs=1"],                 # 5000 greedy steps
}


def client(cwd: Path) -> MlflowClient:
    return MlflowClient(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")


def only_run(cwd: Path):
    c = client(cwd)
    runs = c.search_runs([e.experiment_id for e in c.search_experiments()])
    assert len(runs) == 1, [r.info.run_id for r in runs]
    return runs[0]


def checkpoint_iteration(path: Path) -> int:
    from dpnlab.seed_run import read_checkpoint
    return int(read_checkpoint(path)["loop"]["iteration"])


def start_train(cwd: Path, args: list[str], run_dir: str = "runs/r") -> subprocess.Popen:
    """``dpnlab train`` in the background, on a store created beforehand: MLflow logs its schema
    migrations of a fresh store on stderr, and the test counts the lines there."""
    from dpnlab.store.tracking import open_store
    open_store(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")
    return subprocess.Popen([*dpnlab_command(), "train", *SMOKE, *args, f"hydra.run.dir={run_dir}"], cwd=cwd,
                            env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 900) -> None:
    """Until ``path`` exists; the process is killed when the test gives up (no orphans)."""
    deadline = time.monotonic() + timeout
    while not path.is_file():
        assert proc.poll() is None, f"run ended early: {proc.communicate()[1][-2000:]}"
        if time.monotonic() > deadline:
            proc.kill()
            proc.communicate()
            raise AssertionError("no checkpoint in time")
        time.sleep(0.05)


def stop(proc: subprocess.Popen, sig: int) -> tuple[int, str]:
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=600)
    return proc.returncode, err


# ------------------------------------------------------------------------------ signals
SIGNAL_CASES = [   # (phase, signal, resume afterwards): each phase and each signal by default
    ("initialisation", signal.SIGTERM, True),
    # resumed in the slow twin; a resume after a kill inside an iteration is checked value for
    # value by test_reliability's kill -9 test
    ("iteration", signal.SIGINT, False),
    ("evaluation", signal.SIGTERM, False),    # its resume repeats the 5000 greedy steps: slow below
    pytest.param("initialisation", signal.SIGINT, True, marks=pytest.mark.slow),
    pytest.param("iteration", signal.SIGTERM, True, marks=pytest.mark.slow),
    pytest.param("evaluation", signal.SIGINT, True, marks=pytest.mark.slow),
]


@pytest.mark.parametrize("phase, sig, resume", SIGNAL_CASES,
                         ids=lambda v: v if isinstance(v, str) else getattr(v, "name", "resume" if v else "no-resume"))
def test_signal_in_each_phase_kills_the_run_and_resume_from_elsewhere_completes_it(tmp_path, phase, sig, resume):
    proc = start_train(tmp_path, ["iterations=1", *PHASES[phase]])
    ckpt = tmp_path / "runs" / "r" / "checkpoint.pt"
    wait_for(ckpt, proc)            # written when the run starts (iteration 0): the phase begins now
    time.sleep(1.5)
    code, err = stop(proc, sig)
    assert code == 128 + sig, (code, err[-2000:])
    lines = error_lines(err)
    assert len(lines) == 1 and lines[0].startswith(f"dpnlab: interrupted ({sig.name})"), err[-2000:]
    assert "Traceback" not in err and "marked KILLED" in lines[0]
    run = only_run(tmp_path)
    assert run.info.status == "KILLED"
    assert run.data.tags["ended_in"] == phase and run.data.tags["killed_by"] == sig.name
    assert run.data.tags["status"] == "killed"
    assert checkpoint_iteration(ckpt) == 0     # valid, and the interrupted iteration is not in it

    if not resume:
        return
    elsewhere = tmp_path / "elsewhere"        # resume works from any directory
    elsewhere.mkdir()
    res = run_cli(["train", f"resume={tmp_path / 'runs' / 'r'}"], cwd=elsewhere, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    assert list(elsewhere.iterdir()) == []     # no store, no Hydra dir, no demo cache left there
    done = only_run(tmp_path)
    assert done.info.run_id == run.info.run_id and done.info.status == "FINISHED"
    assert checkpoint_iteration(ckpt) == 1
    steps = [m.step for m in client(tmp_path).get_metric_history(run.info.run_id, "train/avg_reward")]
    assert steps == [10]                       # smoke: 2 episodes × 5 steps, logged once
    if phase == "initialisation":
        assert [m.step for m in client(tmp_path).get_metric_history(run.info.run_id, "init/loss")] == [0]


def test_divergence_during_demo_initialisation_marks_the_run_failed(tmp_path, capsys):
    """Seen: 'diverged at iteration None … (MLflow run marked FAILED)' with the run RUNNING.
    In-process (the CLI's main): no signal is involved."""
    from dpnlab.store.tracking import open_store
    open_store(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")    # no migration lines on stderr
    # η=1e30: exp(η·A) of Eq. 17 overflows at the first minibatch of Algorithm 2
    proc = run_inproc(["train", *SMOKE, "algo=ddpn", "eta=1e30", "init=demo"], tmp_path, capsys)
    lines = error_lines(proc.stderr)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert len(lines) == 1 and "diverged during demo initialisation" in lines[0], lines
    run = only_run(tmp_path)
    assert run.info.status == "FAILED" and run.data.tags["status"] == "diverged"
    assert run.data.tags["diverged_iteration"] == "0" and run.data.tags["ended_in"] == "initialisation"


def test_a_failure_at_the_end_is_not_finished_and_resume_repeats_the_end(tmp_path, capsys):
    """A run whose iterations are all checkpointed but whose MLflow run did not end FINISHED
    (the artifact upload failed, a kill during it) is completed by resume, not 'already finished'.
    In-process: no signal is involved, and each CLI process would cost seconds of imports."""
    ok = run_inproc(["train", *SMOKE, "iterations=1", "hydra.run.dir=runs/r"], tmp_path, capsys)
    assert ok.returncode == 0, ok.stderr[-2000:]
    run = only_run(tmp_path)
    client(tmp_path).set_terminated(run.info.run_id, "FAILED")
    res = run_inproc(["train", "resume=runs/r"], tmp_path, capsys)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "already finished" not in res.stdout
    assert only_run(tmp_path).info.status == "FINISHED"
    again = run_inproc(["train", "resume=runs/r"], tmp_path, capsys)
    assert again.returncode == 0 and "already finished" in again.stdout


# ------------------------------------------------------------------------------ concurrent use
def test_a_live_run_dir_is_locked_against_a_second_resume(tmp_path, capsys):
    proc = start_train(tmp_path, ["iterations=2", *PHASES["iteration"]])
    run_dir = tmp_path / "runs" / "r"
    try:
        wait_for(run_dir / "checkpoint.pt", proc)
        second = run_inproc(["train", f"resume={run_dir}"], tmp_path, capsys)
        lines = error_lines(second.stderr)
        assert second.returncode == 2 and len(lines) == 1, second.stderr
        assert "in use by a live run" in lines[0] and str(proc.pid) in lines[0]
        assert proc.poll() is None                 # the live run goes on
    finally:
        code, _ = stop(proc, signal.SIGTERM)
    assert code == 143
    assert only_run(tmp_path).info.status == "KILLED"
    from dpnlab.jobs.ending import run_dir_lock
    with run_dir_lock(run_dir):                  # the lock went with the process: a resume may start now
        pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ui_and_train_started_together_on_a_fresh_store(tmp_path):
    """Seen: `dpnlab ui` and `dpnlab train` on a fresh store: 'duplicate column name' in training."""
    ui = subprocess.Popen([*dpnlab_command(), "ui", "--port", str(_free_port())], cwd=tmp_path, env=cli_env(),
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        res = run_cli(["train", *SMOKE, "iterations=1"], cwd=tmp_path, timeout=900)
        assert res.returncode == 0, res.stderr[-3000:]
        assert only_run(tmp_path).info.status == "FINISHED"
        assert ui.poll() is None, ui.stderr.read()[-3000:]
    finally:
        os.killpg(ui.pid, signal.SIGTERM)      # the session this test started (server and its worker)
        ui.wait(timeout=60)


def test_ui_creates_a_fresh_store_under_the_store_lock(tmp_path, monkeypatch):
    """Without starting a server: ``dpnlab ui`` builds the schema through tracking.open_store
    (the lock training takes) before it becomes the MLflow server."""
    from dpnlab.commands import ui as ui_mod
    from dpnlab.store.sqlite_store import sqlite_path
    seen = {}

    def fake_execve(path, cmd, env):
        db = sqlite_path(cmd[cmd.index("--backend-store-uri") + 1])
        seen["tables"] = run_count(db) == 0 and db.is_file() and Path(f"{db}.lock").is_file()
        raise SystemExit(0)

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(ui_mod.os, "execve", fake_execve)
    with pytest.raises(SystemExit):
        ui_mod.ui(["--port", "1"])
    assert seen["tables"]


# ------------------------------------------------------------------------------ bad input, other commands
OTHER_COMMANDS = [
    ("demo", ["learn.demo_samples=0"], ["learn.demo_samples", ">= 1"]),
    ("demo", ["demo.out={d}"], ["demo.out", "is a directory"]),
    ("demo", ["demo.out={d}/afile/x.npz"], ["demo.out", "not a folder"]),
    ("sweep", ["seed=range(0)"], ["seed", "no values"]),
    ("sweep", ["=1"], ["=1", "no key"]),
    ("sweep", ["seed=${{oc.env:DPNLAB_TEST_UNSET}}"], ["seed", "DPNLAB_TEST_UNSET"]),
]


@pytest.mark.parametrize("command, args, needles", OTHER_COMMANDS,
                         ids=[f"{c} {' '.join(a)}" for c, a, _ in OTHER_COMMANDS])
def test_bad_input_of_demo_and_sweep(tmp_path, capsys, command, args, needles):
    (tmp_path / "afile").write_text("")
    args = [a.format(d=tmp_path) for a in args]
    proc = run_inproc([command, *SMOKE, *args], tmp_path, capsys)
    assert_input_error(proc, tmp_path, *needles)
    assert not list(tmp_path.rglob(".hydra")) and not (tmp_path / "runs").exists()


def test_threads_above_the_cores_warns_with_the_number(tmp_path, capsys):
    from dpnlab.preflight import cores, warn_threads
    warn_threads(cores() + 3)
    err = capsys.readouterr().err
    assert f"threads={cores() + 3}" in err and f"{cores()} CPU cores" in err


# ------------------------------------------------------------------------------ what a person made
def test_human_demo_with_a_directory_as_out_is_refused_before_the_prompt(tmp_path):
    proc = subprocess.run([*dpnlab_command(), "demo", *SMOKE, "mode=human", "learn.demo_samples=2",
                           f"out={tmp_path}"], input="1\n2\n", cwd=tmp_path, env=cli_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = error_lines(proc.stderr)
    assert len(lines) == 1 and "is a directory" in lines[0]
    assert "[view:" not in proc.stdout                 # nobody was asked to type anything


def test_human_demo_that_cannot_be_saved_goes_to_a_printed_fallback(tmp_path, capsys, monkeypatch):
    """The out check passes, then saving fails (here: out turns into a directory meanwhile)."""
    import io

    from dpnlab import demos
    out = tmp_path / "demo.npz"
    real_check = demos.check_out

    def check_then_break(path):
        real_check(path)
        Path(path).mkdir()

    monkeypatch.setattr(demos, "check_out", check_then_break)
    monkeypatch.setattr(sys, "stdin", io.StringIO("3\n7\n"))   # then EOF: keep the 2 typed
    proc = run_inproc(["demo", *SMOKE, "mode=human", "learn.demo_samples=5", f"out={out}"], tmp_path, capsys)
    assert proc.returncode == 1, proc.stderr
    lines = error_lines(proc.stderr)
    assert len(lines) == 1 and "the 2 transitions are saved in " in lines[0], proc.stderr
    fallback = Path(lines[0].rsplit("saved in ", 1)[1])
    with np.load(fallback) as z:
        assert z["actions"].tolist() == [3, 7]


def test_files_dpnlab_writes_get_the_users_umask(tmp_path):
    from dpnlab import demos
    from dpnlab.config import compose
    from dpnlab.seed_run import Run
    old = os.umask(0o022)
    try:
        cfg = compose(SMOKE)
        run = Run(cfg, tmp_path)
        ckpt = run.save_checkpoint(tmp_path / "checkpoint.pt", None)
        batch = demos.record(run.env, 3, cfg.learn.steps, 0)
        demo = demos.save(tmp_path / "d.npz", batch, demos.env_meta(run.env, cfg.task.env_id, cfg.task.kwargs))
    finally:
        os.umask(old)
    for path in (ckpt, demo):
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, (path, oct(path.stat().st_mode))


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_an_unreadable_demo_file_is_not_called_corrupt(tmp_path):
    from dpnlab.demos import load
    from dpnlab.errors import DemoError
    f = tmp_path / "d.npz"
    f.write_bytes(b"x")
    f.chmod(0)
    with pytest.raises(DemoError, match="permission denied"):
        load(f, {})


def test_a_demo_file_that_is_a_directory_is_not_called_missing(tmp_path):
    from dpnlab.demos import load
    from dpnlab.errors import DemoError
    with pytest.raises(DemoError, match="is a directory"):
        load(tmp_path, {})


def test_usage_with_no_arguments_is_an_error_on_stderr_help_is_stdout(tmp_path):
    none = run_cli([], cwd=tmp_path, timeout=900)
    assert none.returncode == 2 and "usage: dpnlab" in none.stderr and none.stdout == ""
    asked = run_cli(["--help"], cwd=tmp_path, timeout=900)
    assert asked.returncode == 0 and "usage: dpnlab" in asked.stdout


def test_checkpoint_records_the_resolved_tracking_uri(tmp_path, monkeypatch):
    """What makes resume work from any directory: the URI in the checkpoint is absolute."""
    monkeypatch.chdir(tmp_path)
    from dpnlab.store.tracking import resolve_uri
    assert resolve_uri(None) == f"sqlite:///{tmp_path.resolve() / 'runs' / 'mlflow.db'}"
    assert resolve_uri("sqlite:///rel/m.db") == f"sqlite:///{tmp_path.resolve() / 'rel' / 'm.db'}"
    assert resolve_uri("http://h:5000") == "http://h:5000"


def test_discarding_a_hydra_dir_keeps_anything_else(tmp_path, monkeypatch):
    from dpnlab.jobs.ending import discard_hydra_dir
    monkeypatch.chdir(tmp_path)
    own = tmp_path / "runs" / "hydra" / "day" / "time"
    (own / ".hydra").mkdir(parents=True)
    (own / "train.log").write_text("")
    assert discard_hydra_dir(own, "train") and not (tmp_path / "runs").exists()   # and its empty parents
    (tmp_path / ".hydra").mkdir()
    assert not discard_hydra_dir(tmp_path, "train")                               # hydra.run.dir=.
    kept = tmp_path / "k"
    (kept / ".hydra").mkdir(parents=True)
    (kept / "notes.txt").write_text("mine")
    assert not discard_hydra_dir(kept, "train") and (kept / "notes.txt").is_file()


def test_sigterm_during_a_sweep_ends_its_parent_and_its_job_runs_killed(tmp_path):
    """A stopped sweep leaves nothing RUNNING: the job it was in (KILLED by the job's guard) and
    the sweep's parent run (KILLED by the CLI: Hydra's end-of-multirun callback never runs)."""
    proc = subprocess.Popen([*dpnlab_command(), "sweep", "experiment=smoke", "seed=0,1", "iterations=8"],
                            cwd=tmp_path, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not list((tmp_path / "runs" / "sweeps").glob("*/*/0-*/job.json")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else "slow"
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    c = MlflowClient(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    runs = c.search_runs([c.get_experiment_by_name("smoke").experiment_id])
    parent = [r for r in runs if r.data.tags.get("dpnlab.kind") == "sweep"]
    jobs = [r for r in runs if r.data.tags.get("dpnlab.kind") != "sweep"]
    assert len(parent) == 1 and parent[0].info.status == "KILLED" and parent[0].data.tags["status"] == "killed"
    assert jobs and all(r.info.status in ("KILLED", "FINISHED") for r in jobs), [r.info.status for r in jobs]
    assert any(r.info.status == "KILLED" for r in jobs)
