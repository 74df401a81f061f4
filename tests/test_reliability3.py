"""Stops that land inside a store write, a seed of a group ending alone, group dirs
and group resume, exact resume after the replay wraps, signals in launcher workers.

Each test runs in its own temporary working directory (its own ``runs/`` store).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from conftest import cli_env, dpnlab_command, error_lines, run_count
from mlflow.tracking import MlflowClient
from test_cli import assert_input_error, run_inproc

SMOKE = ["experiment=smoke", "threads=1"]


def client(cwd: Path) -> MlflowClient:
    return MlflowClient(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")


def all_runs(cwd: Path) -> list:
    c = client(cwd)
    return c.search_runs([e.experiment_id for e in c.search_experiments()])


def by_seed(cwd: Path) -> dict[int, object]:
    return {int(r.data.params["seed"]): r for r in all_runs(cwd)}


def metric_series(cwd: Path, run) -> dict[str, list[tuple[int, float]]]:
    c = client(cwd)
    return {k: sorted((m.step, m.value) for m in c.get_metric_history(run.info.run_id, k))
            for k in run.data.metrics if not k.startswith("time/")}


def python(script: str, cwd: Path, *args: str) -> subprocess.Popen:
    """A Python child running ``script`` (stdout/stderr piped, text)."""
    env = cli_env()
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(script), *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


# ------------------------------------------------------------------------------ 3. stops inside a store write
RANDOM_STOPS = """
    import os, random, signal, sys, threading, time
    from pathlib import Path
    import dpnlab.metrics  # noqa: F401  (imported before any signal flies)
    from dpnlab.jobs.ending import Phase, ended_run, signal_handlers
    from dpnlab.store.tracking import Tracker
    root, n, seed = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    rng = random.Random(seed)
    uri = f"sqlite:///{root / 'runs' / 'mlflow.db'}"
    Tracker(uri, "stops", str(root / "art"))          # the store exists before the first stop
    for k in range(n):
        with signal_handlers():                      # one process's life: one stop each
            tracker = Tracker(uri, "stops", str(root / "art"))
            sig = rng.choice([signal.SIGINT, signal.SIGTERM])
            threading.Timer(rng.uniform(0.0, 0.25), os.kill, (os.getpid(), sig)).start()
            t0 = time.monotonic()
            try:
                with ended_run(tracker, root, Phase()):
                    tracker.start(f"r{k}", {"a": "1"}, {"x": "y"})
                    i = 0
                    while True:                      # the iteration loop's store writes, nothing else
                        tracker.log_metrics({"m": float(i), "n": 2.0}, step=i)
                        tracker.set_tags({"i": str(i)})
                        i += 1
            except KeyboardInterrupt:
                pass
            print(k, f"{time.monotonic() - t0:.2f}", tracker.run_id, flush=True)
"""


def test_stops_at_random_moments_of_many_short_runs_end_each_run_and_never_hang(tmp_path):
    """Seen: a SIGINT inside ``log_batch`` left the connection holding sqlite's lock; the run's
    ending then retried "database is locked" for minutes, deaf to more signals. 24 runs, each
    stopped at a random moment of its store writes: every one ends KILLED at once."""
    (tmp_path / "runs").mkdir()
    proc = python(RANDOM_STOPS, tmp_path, str(tmp_path), "24", "18")
    try:
        out, err = proc.communicate(timeout=150)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"a stop hung: {out[-1500:]} {err[-1500:]}") from None
    assert proc.returncode == 0, err[-3000:]
    rows = [ln.split() for ln in out.splitlines()]
    assert len(rows) == 24, out
    assert max(float(r[1]) for r in rows) < 5.0, out           # no stop waited on a lock
    assert "database is locked" not in err and "could not" not in err, err[-3000:]
    runs = {r.info.run_id: r for r in all_runs(tmp_path)}
    started = [r[2] for r in rows if r[2] != "None"]
    assert len(started) >= 12, out                              # most stops landed in the write loop
    for run_id in started:
        assert runs[run_id].info.status == "KILLED", (run_id, runs[run_id].info.status)
        assert runs[run_id].data.tags["status"] == "killed"
    assert all(r.info.status != "RUNNING" for r in runs.values())


BUSY_STOP = """
    import sys, time
    from pathlib import Path
    from dpnlab.jobs import ending
    from dpnlab.jobs.ending import Phase, ended_run, signal_handlers
    from dpnlab.store.tracking import Tracker
    root, limit = Path(sys.argv[1]), float(sys.argv[2])
    ending.STOP_LIMIT, ending.STOP_SECONDS = limit, 1.0
    with signal_handlers():
        tracker = Tracker(f"sqlite:///{root / 'runs' / 'mlflow.db'}", "busy", str(root / "art"))
        with ended_run(tracker, root, Phase()):
            tracker.start("r", {"a": "1"}, {})
            print("started", flush=True)
            while True:
                tracker.log_metrics({"m": 1.0}, step=0)
                time.sleep(0.01)
"""


@contextlib.contextmanager
def _busy_child(tmp_path: Path, limit: float):
    """A child writing metrics, then the store locked by this test (another process's write);
    the child killed if still alive and the lock released at the end."""
    (tmp_path / "runs").mkdir()
    proc = python(BUSY_STOP, tmp_path, str(tmp_path), str(limit))
    assert proc.stdout.readline().strip() == "started", proc.communicate()[1][-3000:]
    con = sqlite3.connect(tmp_path / "runs" / "mlflow.db", timeout=30, isolation_level=None)
    con.execute("BEGIN EXCLUSIVE")
    time.sleep(0.5)                    # the child is now blocked in a write (sqlite's busy wait, in C)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        con.rollback()
        con.close()


def test_a_second_signal_ends_a_stop_that_waits_on_a_busy_store_at_once(tmp_path):
    with _busy_child(tmp_path, limit=600) as proc:
        proc.send_signal(signal.SIGTERM)
        time.sleep(1.5)
        assert proc.poll() is None                       # the first: the write is not cut in half
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
        took = time.monotonic() - t0
    assert proc.returncode == 143, err[-2000:]
    assert took < 3.0, took
    lines = error_lines(err)
    assert lines == ["dpnlab: SIGTERM again while stopping: exiting now (runs not yet marked KILLED stay RUNNING; "
                     "resume= continues them)"], err[-2000:]


def test_a_stop_on_a_store_that_stays_busy_is_bounded(tmp_path):
    """No second signal: the stop still ends within STOP_LIMIT (here 4 s, default 60 s)."""
    with _busy_child(tmp_path, limit=4) as proc:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - t0
    assert proc.returncode == 130, err[-2000:]
    assert took < 8.0, took
    assert "dpnlab: SIGINT stop took over 4 s: exiting now" in err


def test_a_signal_inside_mlflow_code_outside_the_tracker_is_held_until_it_returns():
    """A client call made directly (``MlflowClient.get_run`` in the sweep's mark of killed jobs):
    the stop waits for the store's frames to be gone, then arrives."""
    from dpnlab.jobs import ending
    ns = {"__name__": "sqlalchemy.orm.fake", "sys": sys}
    exec("def frame():\n    return sys._getframe()", ns)
    inside = ns["frame"]()
    with ending.signal_handlers():
        try:
            ending._handler(signal.SIGTERM, inside)        # as if it landed in sqlalchemy: held
        except ending.Interrupted:
            pytest.fail("the stop was raised inside the store's code")
        assert ending._STATE["pending"] == signal.SIGTERM
        with pytest.raises(ending.Interrupted) as err:      # delivered out here (the SIGALRM poll)
            time.sleep(2)
        assert err.value.signum == signal.SIGTERM
    assert ending._STATE == {"deferring": 0, "pending": 0, "stopping": 0}


def test_a_stop_inside_a_tracker_call_is_raised_when_the_call_returns(tmp_path):
    from dpnlab.jobs import ending
    from dpnlab.store.held_stops import store_call
    with ending.signal_handlers():
        with pytest.raises(ending.Interrupted):
            with store_call():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.2)                   # the handler ran here and held the stop
                done = True
        assert done


@pytest.mark.slow
def test_cli_runs_stopped_at_random_moments_end_killed_and_resume(tmp_path):
    """Real ``dpnlab train`` runs, a signal at a random moment of each (start-up, iterations,
    metric writes, the end): every run ends with a true status, within seconds of the signal."""
    import random
    rng = random.Random(3)
    from dpnlab.store.tracking import open_store
    open_store(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    for k in range(6):
        sig = rng.choice([signal.SIGINT, signal.SIGTERM])
        proc = subprocess.Popen([*dpnlab_command(), "train", *SMOKE, "iterations=6", f"hydra.run.dir=runs/r{k}",
                                 "tracking.experiment=cli"], cwd=tmp_path, env=cli_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 300
        while not (tmp_path / "runs" / f"r{k}" / "checkpoint.pt").is_file():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 2.0))
        proc.send_signal(sig)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=60)
        assert time.monotonic() - t0 < 15, err[-2000:]
        assert proc.returncode in (0, 128 + sig), err[-2000:]
        assert "Traceback" not in err and "database is locked" not in err, err[-2000:]
    runs = all_runs(tmp_path)
    assert len(runs) == 6 and all(r.info.status in ("KILLED", "FINISHED") for r in runs)


# ------------------------------------------------------------------------------ 6. a seed ends alone
def _group_cfg(*extra: str):
    from dpnlab.config import compose
    return compose([*SMOKE, "device=cpu", "seeds=[0,1]", *extra])


def _single_history(cfg, seed: int, root: Path) -> list[dict]:
    from dpnlab.jobs.group_job import seed_config
    from dpnlab.seed_run import Run
    run = Run(seed_config(cfg, seed), root)
    run.initialise()
    return [{k: v for k, v in run.iteration().items() if not k.startswith("time/")} for _ in range(cfg.iterations)]


def _assert_equals_single(cwd: Path, run, hist: list[dict]) -> None:
    got = metric_series(cwd, run)
    for key in ("train/avg_reward", "eval/avg_reward", "loss", "bellman_error"):
        assert [v for _, v in got[key]] == [h[key] for h in hist], key


def test_a_seed_diverging_in_demo_initialisation_stops_alone(tmp_path, monkeypatch, one_thread):
    """Seed 1's demonstrations carry an inf reward: Algorithm 2 diverges for it alone."""
    from dpnlab import seed_run
    from dpnlab.jobs.group_job import train_group
    monkeypatch.chdir(tmp_path)
    real = seed_run.demonstrations

    def poisoned(cfg, env, root):
        batch, source = real(cfg, env, root)
        if cfg.seed == 1:
            batch.rewards[:] = math.inf
        return batch, source

    monkeypatch.setattr(seed_run, "demonstrations", poisoned)
    cfg = _group_cfg("init=demo")
    rows = train_group(cfg, out_dir=tmp_path / "g")
    assert [r["status"] for r in rows] == ["finished", "diverged"]
    runs = by_seed(tmp_path)
    assert runs[1].info.status == "FAILED" and runs[1].data.tags["status"] == "diverged"
    assert runs[1].data.tags["ended_in"] == "initialisation" and runs[1].data.tags["diverged_iteration"] == "0"
    assert runs[0].info.status == "FINISHED"
    monkeypatch.setattr(seed_run, "demonstrations", real)
    _assert_equals_single(tmp_path, runs[0], _single_history(cfg, 0, tmp_path))


@pytest.mark.parametrize("where", ["initialisation", "checkpoint"])
def test_a_seed_diverging_at_its_checkpoint_stops_alone(tmp_path, monkeypatch, one_thread, where):
    """A Diverged raised in the phases after Algorithm 2 or an iteration (the checkpoint) for
    seed 1 ends seed 1 alone (it ended the whole group: every seed's guard saw it)."""
    from dpnlab import seed_run
    from dpnlab.errors import Diverged
    from dpnlab.jobs.group_job import train_group
    monkeypatch.chdir(tmp_path)
    real = seed_run.Run.save_checkpoint
    at = 0 if where == "initialisation" else 1

    def save(self, path, run_id):
        if self.cfg.seed == 1 and self.state.iteration == at and len(self.memory):   # not the start's
            raise Diverged("poisoned: non-finite parameters in the checkpoint")
        return real(self, path, run_id)

    monkeypatch.setattr(seed_run.Run, "save_checkpoint", save)
    cfg = _group_cfg("iterations=3", "init=demo")
    rows = train_group(cfg, out_dir=tmp_path / "g")
    assert [r["status"] for r in rows] == ["finished", "diverged"]
    runs = by_seed(tmp_path)
    assert runs[1].info.status == "FAILED" and runs[1].data.tags["ended_in"] == where
    assert runs[1].data.tags["diverged_iteration"] == str(at)
    assert runs[0].info.status == "FINISHED"
    monkeypatch.setattr(seed_run.Run, "save_checkpoint", real)
    _assert_equals_single(tmp_path, runs[0], _single_history(cfg, 0, tmp_path))


def test_a_divergence_in_update_p_network_is_recorded_there_not_in_evaluation(tmp_path, monkeypatch, one_thread):
    """Seen: ``ended_in=evaluation`` on runs that diverged in UpdatePNetwork."""
    from dpnlab.jobs.group_job import train_group
    from dpnlab.seeds.group import Group
    monkeypatch.chdir(tmp_path)
    real = Group.iteration
    calls = []

    def iteration(self, progress=None):
        if len(calls) == 1:
            self.runs[1].memory.rewards[:] = math.inf      # seed 1's D poisoned: its next update blows up
        calls.append(1)
        return real(self, progress)

    monkeypatch.setattr(Group, "iteration", iteration)
    cfg = _group_cfg("algo=ddpn", "iterations=3", "learn.update_every=iteration")
    train_group(cfg, out_dir=tmp_path / "g")
    runs = by_seed(tmp_path)
    assert runs[1].info.status == "FAILED" and runs[1].data.tags["diverged_iteration"] == "2"
    assert "UpdatePNetwork" in runs[1].data.tags["diverged"]
    assert runs[1].data.tags["ended_in"] == "update"
    assert runs[0].info.status == "FINISHED"
    monkeypatch.setattr(Group, "iteration", real)
    _assert_equals_single(tmp_path, runs[0], _single_history(cfg, 0, tmp_path))


def test_the_stop_line_of_a_group_names_every_run(tmp_path):
    from dpnlab.store.tracking import open_store
    open_store(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    proc = subprocess.Popen([*dpnlab_command(), "train", *SMOKE, "seeds=[0,1]", "iterations=2", "learn.epochs=100",
                             "hydra.run.dir=runs/g"], cwd=tmp_path, env=cli_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (tmp_path / "runs" / "g" / "seed1" / "checkpoint.pt").is_file():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err[-2000:]
    lines = error_lines(err)
    assert len(lines) == 1, err[-2000:]
    runs = by_seed(tmp_path)
    assert {r.info.status for r in runs.values()} == {"KILLED"}
    for r in runs.values():
        assert r.info.run_id in lines[0]
    assert lines[0].startswith("dpnlab: interrupted (SIGTERM): MLflow runs ") and "resume=" in lines[0]


def test_a_stop_during_side_by_side_updates_does_not_wait_for_them(tmp_path):
    """threads=2: the two seeds update at once in dpnlab.seeds.threads.SeedThreads (daemon threads). A
    SIGTERM in the middle of a long update (U=3000: minutes) ends both runs KILLED within
    seconds; the updates in flight are abandoned with the process, not awaited."""
    from dpnlab.store.tracking import open_store
    open_store(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    proc = subprocess.Popen([*dpnlab_command(), "train", *SMOKE, "threads=2", "seeds=[0,1]", "iterations=2",
                             "learn.epochs=3000", "hydra.run.dir=runs/g"], cwd=tmp_path, env=cli_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (tmp_path / "runs" / "g" / "seed1" / "job.json").is_file():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
        time.sleep(0.05)
    time.sleep(8)                       # inside the first episode's update (3000 epochs of D)
    assert proc.poll() is None
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert time.monotonic() - t0 < 30, err[-2000:]
    assert proc.returncode == 143, err[-2000:]
    runs = by_seed(tmp_path)
    assert {r.info.status for r in runs.values()} == {"KILLED"}
    assert "Traceback" not in err and "Fatal Python error" not in err, err[-2000:]


# ------------------------------------------------------------------------------ 7. nothing left behind
@pytest.mark.parametrize("args, needles", [
    (["learn.precision=bf16", "algo=random"], ["learn.precision", "bf16"]),
    (["init=demo", "init.demo_file=/nonexistent/demo.npz"], ["/nonexistent/demo.npz"]),
], ids=["bf16-random", "missing-demo-file"])
def test_bad_input_found_inside_a_group_job_leaves_no_dirs(tmp_path, capsys, args, needles):
    proc = run_inproc(["train", *SMOKE, "seeds=[0,1]", *args], tmp_path, capsys)
    assert_input_error(proc, tmp_path, *needles)
    assert not list(tmp_path.rglob("group.json")) and not list(tmp_path.rglob("seed*"))
    assert not list(tmp_path.rglob(".hydra")), "the job's Hydra dir was left behind"


def test_a_stop_before_the_group_runs_exist_leaves_no_dirs(tmp_path, capsys, monkeypatch):
    """SIGTERM while the second seed's env is being built (no MLflow run yet)."""
    from dpnlab import seed_run
    from dpnlab.jobs.ending import Interrupted
    real = seed_run.Run.__init__

    def init(self, cfg, root):
        if cfg.seed == 1:
            raise Interrupted(signal.SIGTERM)
        real(self, cfg, root)

    monkeypatch.setattr(seed_run.Run, "__init__", init)
    proc = run_inproc(["train", *SMOKE, "seeds=[0,1]"], tmp_path, capsys)
    assert proc.returncode == 143, proc.stderr
    assert error_lines(proc.stderr) == ["dpnlab: interrupted (SIGTERM)"]
    assert run_count(tmp_path / "runs" / "mlflow.db") == 0
    assert not list(tmp_path.rglob("group.json")) and not list(tmp_path.rglob("seed*"))
    assert not list(tmp_path.rglob(".hydra"))


# ------------------------------------------------------------------------------ 8. group resume
def test_group_resume_leaves_a_diverged_seed_ended_and_says_so(tmp_path, capsys, monkeypatch):
    from dpnlab import seed_run
    from dpnlab.errors import Diverged
    from dpnlab.jobs.group_job import train_group
    monkeypatch.chdir(tmp_path)
    real = seed_run.Run.save_checkpoint

    def save(self, path, run_id):
        if self.cfg.seed == 1 and self.state.iteration == 1:
            raise Diverged("poisoned")
        return real(self, path, run_id)

    monkeypatch.setattr(seed_run.Run, "save_checkpoint", save)
    train_group(_group_cfg(), out_dir=tmp_path / "g")
    monkeypatch.setattr(seed_run.Run, "save_checkpoint", real)
    before = by_seed(tmp_path)
    assert before[1].info.status == "FAILED"
    ckpt = (tmp_path / "g" / "seed1" / "checkpoint.pt").read_bytes()

    proc = run_inproc(["train", f"resume={tmp_path / 'g'}", "iterations=3"], tmp_path, capsys)
    assert proc.returncode == 3, proc.stderr                  # the group did not finish: seed 1 diverged
    assert "seed 1 ended diverged at iteration 1" in proc.stdout and "not resumed" in proc.stdout
    after = by_seed(tmp_path)
    assert after[1].info.status == "FAILED" and after[1].data.tags["status"] == "diverged"
    assert (tmp_path / "g" / "seed1" / "checkpoint.pt").read_bytes() == ckpt
    assert after[0].info.status == "FINISHED"
    assert [s for s, _ in metric_series(tmp_path, after[0])["train/avg_reward"]] == [10, 20, 30]


KILL_IN_START_UP = """
    import os, signal, sys
    from pathlib import Path
    from dpnlab import seed_run
    from dpnlab.jobs import tracked_run
    from dpnlab.jobs.group_job import train_group
    from dpnlab.config import compose
    where = sys.argv[1]
    real_start, real_save = tracked_run._start, seed_run.Run.save_checkpoint

    def start(cfg, m, tags):
        if m.seed == 1 and where == "before-run":
            os.kill(os.getpid(), signal.SIGKILL)
        real_start(cfg, m, tags)

    def save(self, path, run_id):
        if self.cfg.seed == 1 and where == "before-checkpoint":
            os.kill(os.getpid(), signal.SIGKILL)
        return real_save(self, path, run_id)

    tracked_run._start, seed_run.Run.save_checkpoint = start, save
    train_group(compose(["experiment=smoke", "threads=1", "seeds=[0,1]"]), out_dir=Path("g"))
"""


@pytest.mark.parametrize("where", [pytest.param("before-run", marks=pytest.mark.slow), "before-checkpoint"])
def test_group_resume_after_kill_9_during_start_up(tmp_path, capsys, where, one_thread):
    """kill -9 after seed 0 started, before seed 1's first checkpoint (with or without its
    MLflow run): the resume starts seed 1 afresh and continues seed 0; nothing stays RUNNING."""
    proc = python(KILL_IN_START_UP, tmp_path, where)
    proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert not (tmp_path / "g" / "seed1" / "checkpoint.pt").exists()
    res = run_inproc(["train", "resume=g"], tmp_path, capsys)
    assert res.returncode == 0, res.stderr
    runs = all_runs(tmp_path)
    finished = {int(r.data.params["seed"]): r for r in runs if r.info.status == "FINISHED"}
    assert set(finished) == {0, 1}
    others = [r for r in runs if r.info.status != "FINISHED"]
    assert [r.info.status for r in others] == (["KILLED"] if where == "before-checkpoint" else [])
    from dpnlab.config import compose
    cfg = compose([*SMOKE, "device=cpu", "seeds=[0,1]"])
    for seed in (0, 1):
        _assert_equals_single(tmp_path, finished[seed], _single_history(cfg, seed, tmp_path))


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """A finished 2-seed group and a finished single run (seed 3)."""
    from dpnlab.commands.train import train
    from dpnlab.config import compose
    from dpnlab.jobs.group_job import train_group
    from dpnlab.store.tracking import resolve_uri
    d = tmp_path_factory.mktemp("done")
    here = os.getcwd()
    os.chdir(d)
    try:
        group, one = compose([*SMOKE, "iterations=1", "seeds=[0,1]"]), compose([*SMOKE, "iterations=1", "seed=3"])
        group.tracking.uri = one.tracking.uri = resolve_uri(None)    # as the command does
        train_group(group, out_dir=d / "runs" / "g")
        train(one, out_dir=d / "runs" / "r")
    finally:
        os.chdir(here)
    return d


@pytest.mark.parametrize("args, needles", [
    (["resume={d}/runs/g", "seeds=[0,5]"], ["seeds=[0, 5]", "contradicts", "seeds=[0, 1]"]),
    (["resume={d}/runs/g", "seed=1"], ["seed=1", "resume={d}/runs/g/seed<s>"]),
    (["resume={d}/runs/r", "seeds=[0,1]"], ["seeds=[0, 1]", "contradicts", "seed=3"]),
    (["resume={d}/runs/g/seed1", "seeds=[1]"], ["seeds=[1]", "seed=1"]),
    (["seeds=[0,1]", "seed=3"], ["seed=3", "seeds=[0, 1]"]),
], ids=["group-other-seeds", "group-seed", "run-seeds", "group-seed-dir-seeds", "seeds-and-seed"])
def test_seeds_that_contradict_are_one_line_exit_2(tmp_path, capsys, done, args, needles):
    before = run_count(done / "runs" / "mlflow.db")
    args = [a.replace("{d}", str(done)) for a in args]
    fresh = not any(a.startswith("resume=") for a in args)
    proc = run_inproc(["train", *(SMOKE if fresh else []), *args], tmp_path, capsys)
    assert_input_error(proc, tmp_path, *[n.replace("{d}", str(done)) for n in needles])
    assert not list(tmp_path.rglob(".hydra"))
    assert run_count(done / "runs" / "mlflow.db") == before
    assert {r.info.status for r in all_runs(done)} == {"FINISHED"}


# ------------------------------------------------------------------------------ 9. exact resume after the ring wraps
def test_per_step_dqn_resumed_after_its_replay_wrapped_equals_the_uninterrupted_run(tmp_path, one_thread):
    from dpnlab.config import compose
    from dpnlab.seed_run import Run, read_checkpoint
    cfg = compose([*SMOKE, "device=cpu", "algo=dqn", "algo.replay=16", "iterations=4"])

    def strip(m):
        return {k: v for k, v in m.items() if not k.startswith("time/")}

    ref = Run(cfg, tmp_path)
    assert ref.memory.capacity == 16
    want = [strip(ref.iteration()) for _ in range(4)]

    first = Run(cfg, tmp_path)
    got = [strip(first.iteration()) for _ in range(2)]
    assert len(first.memory) == 16 and first.memory.pos != 0            # 20 samples in 16 slots: wrapped
    path = first.save_checkpoint(tmp_path / "checkpoint.pt", None)
    resumed = Run(cfg, tmp_path)
    resumed.load_checkpoint(read_checkpoint(path))
    got += [strip(resumed.iteration()) for _ in range(2)]
    assert got == want
    for p, q in zip(resumed.agent.net.parameters(), ref.agent.net.parameters()):
        assert torch.equal(p, q)


# ------------------------------------------------------------------------------ 10. signals in launcher workers
AS_A_WORKER = """
    from hydra import compose, initialize_config_module
    from dpnlab.commands.train import train_entry
    with initialize_config_module(config_module="dpnlab_conf", version_base=None):
        dcfg = compose("config", overrides=["experiment=smoke", "threads=1", "iterations=2", "learn.epochs=100"])
    train_entry(dcfg)      # what a joblib/submitit worker calls: dpnlab's entry point never ran here
"""


def test_sigterm_in_a_job_function_run_outside_dpnlabs_entry_point_ends_the_run_killed(tmp_path):
    from dpnlab.store.tracking import open_store
    open_store(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    proc = python(AS_A_WORKER, tmp_path)
    deadline = time.monotonic() + 300
    while not list((tmp_path / "runs" / "jobs").glob("*/checkpoint.pt")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, (proc.returncode, err[-2000:])
    run, = all_runs(tmp_path)
    assert run.info.status == "KILLED" and run.data.tags["killed_by"] == "SIGTERM", run.data.tags
    assert "marked KILLED" in error_lines(err)[-1]


@pytest.mark.slow
def test_sigterm_to_one_joblib_worker_ends_its_job_killed_and_the_sweep_goes_on(tmp_path):
    from dpnlab.store.tracking import open_store
    open_store(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}")
    proc = subprocess.Popen([*dpnlab_command(), "sweep", *SMOKE, "seed=0,1", "iterations=3", "learn.epochs=30",
                             "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "hydra.sweep.dir=runs/sw"],
                            cwd=tmp_path, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 400
    lock = None
    while lock is None:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
        found = [p for p in (tmp_path / "runs" / "sw").glob("0*/checkpoint.pt")]
        lock = found[0].parent / "run.lock" if found else None
        time.sleep(0.1)
    worker = int(lock.read_text())
    assert worker != proc.pid
    os.kill(worker, signal.SIGTERM)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 1, err[-3000:]
    runs = {int(r.data.params["seed"]): r for r in all_runs(tmp_path) if r.data.tags.get("dpnlab.kind") != "sweep"}
    assert runs[0].info.status == "KILLED" and runs[0].data.tags["killed_by"] == "SIGTERM"
    assert runs[1].info.status == "FINISHED"
    assert json.loads((lock.parent / "summary.json").read_text())["status"] == "killed"


def test_resume_takes_the_resumable_keys_given_and_the_checkpoints_own_for_the_rest(tmp_path, monkeypatch, one_thread):
    """resume=: the keys of RESUMABLE given on the command line win (threads, flush_denormal, the
    learn.* how-keys, iterations); one not given keeps the checkpoint's value."""
    from dpnlab.config import compose
    from dpnlab.jobs.group_job import train_group
    from dpnlab.jobs.resume import resolve_resume
    monkeypatch.chdir(tmp_path)
    train_group(_group_cfg("threads=1"), out_dir=tmp_path / "g")
    given = ["threads=2", "flush_denormal=false", "learn.parallel_seeds=1", "iterations=5"]
    cfg = compose([*SMOKE, "device=cpu", f"resume={tmp_path / 'g' / 'seed0'}", *given])
    old, _ = resolve_resume(cfg, given)
    assert (old.threads, old.flush_denormal, old.learn.parallel_seeds, old.iterations) == (2, False, "1", 5)
    assert old.learn.stack == compose([*SMOKE]).learn.stack and old.seed == 0
    kept, _ = resolve_resume(compose([*SMOKE, "device=cpu", f"resume={tmp_path / 'g' / 'seed0'}"]), [])
    assert (kept.threads, kept.flush_denormal) == (1, True)
