"""Resume after kill -9, divergence, sweep fault isolation, and the bad-input table.

Every case runs in its own temporary working directory (its own ``runs/`` store).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import cli_env, dpnlab_command, run_cli, run_count
from mlflow.tracking import MlflowClient
from test_cli import assert_input_error, run_inproc

FAULTS = Path(__file__).parent / "faults"
SMOKE = ["experiment=smoke"]


def client(cwd: Path) -> MlflowClient:
    return MlflowClient(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")


def only_run(cwd: Path, experiment: str):
    c = client(cwd)
    runs = c.search_runs([c.get_experiment_by_name(experiment).experiment_id])
    assert len(runs) == 1, [r.info.run_id for r in runs]
    return runs[0]


def sweep_jobs(runs: list) -> list:
    """The jobs' runs of a sweep, without the sweep's own parent run."""
    return [r for r in runs if r.data.tags.get("dpnlab.kind") != "sweep"]


def series(cwd: Path, run) -> dict[str, list[tuple[int, float]]]:
    c = client(cwd)
    return {k: [(m.step, m.value) for m in sorted(c.get_metric_history(run.info.run_id, k), key=lambda m: m.step)]
            for k in run.data.metrics}


# ------------------------------------------------------------------------------ resume
def _iterations_in(ckpt: Path) -> int:
    try:
        return int(torch.load(ckpt, weights_only=True)["loop"]["iteration"])
    except Exception:   # being replaced right now, or not there yet
        return -1


def test_kill_9_mid_iteration_then_resume_equals_uninterrupted(tmp_path, capsys):
    """The killed run and its resume are processes of their own; the uninterrupted reference and
    the resume of the finished run run in this process (the same code, without seconds of imports)."""
    args = [*SMOKE, "iterations=3", "learn.epochs=4"]
    ref = run_inproc(["train", *args, "tracking.experiment=ref", "hydra.run.dir=runs/ref"], tmp_path, capsys)
    assert ref.returncode == 0, ref.stderr[-2000:]

    job = tmp_path / "runs" / "k"
    proc = subprocess.Popen([*dpnlab_command(), "train", *args, "tracking.experiment=killed", "hydra.run.dir=runs/k"],
                            cwd=tmp_path, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while _iterations_in(job / "checkpoint.pt") < 1:      # one iteration done: kill inside the second
        assert proc.poll() is None and time.monotonic() < deadline, "run ended before it could be killed"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    killed = only_run(tmp_path, "killed")
    assert killed.info.status == "RUNNING"
    # 0 when the kill fell between the checkpoint and the metric write (resume logs them from the
    # checkpoint's history: checked below against the uninterrupted run)
    assert len(series(tmp_path, killed).get("train/avg_reward", [])) in (0, 1, 2)

    res = run_cli(["train", "resume=runs/k"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    a, b = only_run(tmp_path, "ref"), only_run(tmp_path, "killed")
    assert b.info.run_id == killed.info.run_id and b.info.status == "FINISHED"
    sa, sb = series(tmp_path, a), series(tmp_path, b)
    assert set(sa) == set(sb)
    for key in sa:
        steps = [s for s, _ in sb[key]]
        assert steps == sorted(set(steps)), (key, steps)            # no duplicated step
        assert steps == [s for s, _ in sa[key]], key                # no missing step
        if not key.startswith("time/"):
            assert sb[key] == sa[key], key                          # the same values, exactly
    # params were logged once, at the start (MLflow would refuse a changed re-log)
    assert b.data.params == a.data.params | {"tracking.experiment": "killed"}

    again = run_inproc(["train", f"resume={b.info.run_id}"], tmp_path, capsys)   # by MLflow run id
    assert again.returncode == 0
    assert "already finished" in again.stdout
    assert series(tmp_path, only_run(tmp_path, "killed")) == sb


# ------------------------------------------------------------------------------ divergence
def test_divergence_single_run_fails_with_reason(tmp_path, capsys):
    proc = run_inproc(["train", *SMOKE, "algo=ddpn", "eta=1000"], tmp_path, capsys)   # the CLI's main, in-process
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("dpnlab: error:")]
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert len(lines) == 1 and "diverged at iteration 1" in lines[0]
    run = only_run(tmp_path, "smoke")
    assert run.info.status == "FAILED"
    assert run.data.tags["status"] == "diverged"
    assert run.data.tags["diverged_iteration"] == "1"
    assert "loss" in run.data.tags["diverged"] or "max_abs_output" in run.data.tags["diverged"]
    # no checkpoint of a diverged state: only the one written when the run started (iteration 0)
    assert _iterations_in(Path(run.data.tags["out_dir"]) / "checkpoint.pt") == 0


def test_divergence_in_a_sweep_leaves_the_other_jobs(tmp_path):
    proc = run_cli(["sweep", *SMOKE, "algo=ddpn", "eta=1,1000"], cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr[-2000:]
    c = client(tmp_path)
    runs = sweep_jobs(c.search_runs([c.get_experiment_by_name("smoke").experiment_id]))
    by_eta = {r.data.params["eta"]: r for r in runs}
    assert by_eta["1.0"].info.status == "FINISHED"
    assert by_eta["1000.0"].info.status == "FAILED" and by_eta["1000.0"].data.tags["status"] == "diverged"
    assert "diverged" in proc.stdout and "finished" in proc.stdout


# ------------------------------------------------------------------------------ fault isolation
def _fault_env() -> dict[str, str]:
    env = cli_env()
    env["PYTHONPATH"] = os.pathsep.join([str(FAULTS), env.get("PYTHONPATH", "")])
    return env


def test_sweep_with_a_failing_job_keeps_the_others(tmp_path):
    proc = subprocess.run([*dpnlab_command(), "sweep", *SMOKE, "algo=faulty", "seed=0,1,3",
                           f"hydra.searchpath=[file://{FAULTS / 'conf'}]"],
                          cwd=tmp_path, env=_fault_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1, proc.stderr[-3000:]
    c = client(tmp_path)
    runs = sweep_jobs(c.search_runs([c.get_experiment_by_name("smoke").experiment_id]))
    status = {r.data.params["seed"]: r.info.status for r in runs}
    assert status == {"0": "FINISHED", "1": "FAILED", "3": "FINISHED"}
    table = proc.stdout
    assert "sweep summary (3 jobs)" in table and table.count("finished") == 2
    assert "injected fault" in table


@pytest.mark.slow
def test_killed_job_under_submitit_local_is_isolated_and_marked(tmp_path):
    proc = subprocess.run([*dpnlab_command(), "sweep", *SMOKE, "algo=faulty", "seed=0,2,3", "threads=1",
                           "hydra/launcher=submitit_local", f"hydra.searchpath=[file://{FAULTS / 'conf'}]"],
                          cwd=tmp_path, env=_fault_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode != 0
    c = client(tmp_path)
    runs = sweep_jobs(c.search_runs([c.get_experiment_by_name("smoke").experiment_id]))
    status = {r.data.params["seed"]: r.info.status for r in runs}
    assert status == {"0": "FINISHED", "2": "KILLED", "3": "FINISHED"}
    assert "killed" in proc.stdout


# ------------------------------------------------------------------------------ bad input
@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A real demo file and checkpoint (smoke), and broken variants of both."""
    d = tmp_path_factory.mktemp("bad")
    assert run_cli(["demo", *SMOKE, f"demo.out={d / 'demo.npz'}"], cwd=d).returncode == 0
    ok = run_cli(["train", *SMOKE, "iterations=1", "hydra.run.dir=runs/ok"], cwd=d)
    assert ok.returncode == 0, ok.stderr[-2000:]
    ckpt = d / "runs" / "ok" / "checkpoint.pt"
    raw = ckpt.read_bytes()
    (d / "ckpt_trunc.pt").write_bytes(raw[: len(raw) // 3])
    (d / "ckpt_random.pt").write_bytes(np.random.default_rng(1).bytes(2048))
    torch.save({"hello": 1}, d / "ckpt_foreign.pt")
    with np.load(d / "demo.npz") as z:
        a = {k: z[k] for k in z.files}
    np.savez(d / "demo_shape.npz", **dict(a, obs=a["obs"][:, :40]))
    np.savez(d / "demo_dtype.npz", **dict(a, obs=a["obs"].astype(np.float32)))
    np.savez(d / "demo_action.npz", **dict(a, actions=a["actions"] + 1000))
    np.savez(d / "demo_negaction.npz", **dict(a, actions=a["actions"] - 1000))
    r = a["rewards"].copy()
    r[0] = np.nan
    np.savez(d / "demo_nan.npz", **dict(a, rewards=r))
    np.savez(d / "demo_inf.npz", **dict(a, rewards=np.full_like(a["rewards"], np.inf)))
    np.savez(d / "demo_rows.npz", **dict(a, rewards=a["rewards"][:-1]))
    raw = (d / "demo.npz").read_bytes()
    (d / "demo_trunc.npz").write_bytes(raw[: len(raw) // 2])
    (d / "demo_empty.npz").write_bytes(b"")
    return d


D, C = "{d}", "{d}/runs/ok"
BAD_INPUT = [
    # config values
    (["eta=0"], ["eta", "> 0"]),
    (["eta=-0.5"], ["eta"]),
    (["eta=abc"], ["eta"]),
    (["task.n_dof=0"], ["task.n_dof"]),
    (["task.n_dof=2.5"], ["task.n_dof"]),
    (["learn.memory=4"], ["learn.memory", "minibatch"]),
    (["learn.episodes=-1"], ["learn.episodes"]),
    (["learn.steps=0"], ["learn.steps"]),
    (["learn.gamma=1.5"], ["learn.gamma"]),
    (["learn.lr=0"], ["learn.lr"]),
    (["learn.update_every=sometimes"], ["learn.update_every"]),
    (["learn.optimizer=sgd"], ["learn.optimizer"]),
    (["algo.operator=max"], ["algo.operator"]),
    (["iterations=0"], ["iterations"]),
    (["device=tpu"], ["device"]),
    (["algo=dpn", "learn.update_every=step"], ["learn.update_every"]),
    (["algo=supervised"], ["init", "demo"]),
    (["task.colour=red"], ["task.colour", "not in struct"]),
    (["+task.colour=red"], ["task.colour", "not a parameter", "n_dof"]),
    (["eta=0.1,1"], ["eta=0.1,1", "--multirun"]),
    # override syntax and names
    (["learn.foo=1"], ["learn.foo"]),
    (["eta=="], []),
    (["algo=nope"], ["algo/nope"]),
    (["task=nope"], ["task/nope"]),
    (["seed=[1,2"], []),
    # demo files
    (["init=demo", f"init.demo_file={D}/missing.npz"], ["missing.npz", "not found"]),
    (["init=demo", f"init.demo_file={D}/demo_shape.npz"], ["demo_shape.npz", "shape"]),
    (["init=demo", f"init.demo_file={D}/demo_dtype.npz"], ["demo_dtype.npz", "dtype"]),
    (["init=demo", f"init.demo_file={D}/demo_action.npz"], ["demo_action.npz", "out of range"]),
    (["init=demo", f"init.demo_file={D}/demo_negaction.npz"], ["demo_negaction.npz", "out of range"]),
    (["init=demo", f"init.demo_file={D}/demo_nan.npz"], ["demo_nan.npz", "NaN"]),
    (["init=demo", f"init.demo_file={D}/demo_inf.npz"], ["demo_inf.npz", "inf"]),
    (["init=demo", f"init.demo_file={D}/demo_rows.npz"], ["demo_rows.npz", "rewards"]),
    (["init=demo", f"init.demo_file={D}/demo_trunc.npz"], ["demo_trunc.npz", "truncated"]),
    (["init=demo", f"init.demo_file={D}/demo_empty.npz"], ["demo_empty.npz"]),
    (["init=demo", f"init.demo_file={D}/demo.npz", "task.n_dof=3"], ["demo.npz", "actions"]),
    # checkpoints
    ([f"resume={D}/ckpt_trunc.pt"], ["ckpt_trunc.pt", "truncated or corrupt"]),
    ([f"resume={D}/ckpt_random.pt"], ["ckpt_random.pt", "corrupt"]),
    ([f"resume={D}/ckpt_foreign.pt"], ["ckpt_foreign.pt", "not a dpnlab checkpoint"]),
    ([f"resume={D}/nowhere"], ["nowhere"]),
    ([f"resume={C}", "algo=dqn"], ["algo=dqn", "ddpn"]),
    ([f"resume={C}", "task.n_dof=7"], ["task.n_dof", "5"]),
    ([f"resume={C}", "eta=3"], ["eta"]),
    (["resume=0123456789abcdef0123456789abcdef"], ["0123456789abcdef0123456789abcdef"]),
    # values that passed validation and then crashed (or made a FAILED run)
    (["seed=-1"], ["seed", "2**32"]),
    (["seed=9223372036854775809"], ["seed"]),
    (["learn.memory=1000000000000"], ["learn.memory", "memory available"]),
    (["device=cpu:abc"], ["device", "cpu:abc"]),
    (["device=mps"], ["device", "mps"]),
    (["tracking.uri=bogus://x"], ["tracking.uri", "bogus://x"]),
    ([f"tracking.uri=sqlite:///{D}/demo.npz/sub/mlflow.db"], ["tracking.uri", "not a folder"]),
    (["tracking.uri=http://127.0.0.1:9"], ["tracking.uri", "127.0.0.1:9"]),
    ([f"tracking.artifacts={D}/demo.npz/art"], ["tracking.artifacts", "not a folder"]),
    (["seed=${oc.env:DPNLAB_TEST_UNSET_VAR}"], ["seed", "DPNLAB_TEST_UNSET_VAR"]),
    (["=1"], ["'=1'", "no key"]),
    # nothing silently ignored or mislabelled
    (["algo.name=x"], ["algo.name", "ddpn"]),
    (["algo=dqn", "algo.dueling=true"], ["algo.name", "dueling_dqn"]),
    (["algo=random", "algo.dueling=true"], ["algo.dueling", "no dueling variant"]),
    ([f"init.demo_file={D}/demo.npz"], ["init.demo_file", "init=demo"]),
    (["tracking.uri=sqlite:///:memory:"], ["tracking.uri", "memory"]),
    ([f"resume={C}", "experiment=quickstart"], ["experiment=quickstart", "contradicts"]),
    # messages that pointed the wrong way
    (["init=demo", f"init.demo_file={D}"], ["is a directory"]),
    (["init=demo", f"init.demo_file={D}/my", "demo.npz"], ["quoted"]),    # the shell split an unquoted space
]


@pytest.mark.parametrize("overrides, needles", BAD_INPUT, ids=[" ".join(o) for o, _ in BAD_INPUT])
def test_bad_input_table(tmp_path, capsys, files, overrides, needles):
    args = [o.replace("{d}", str(files)) for o in overrides]
    proc = run_inproc(["train", *SMOKE, *args], tmp_path, capsys)
    assert_input_error(proc, tmp_path, *[n.replace("{d}", str(files)) for n in needles])
    assert not list(tmp_path.rglob(".hydra")), "a Hydra run dir was left behind"
    # the good run's checkpoint is untouched and its store still holds exactly one run
    assert run_count(files / "runs" / "mlflow.db") == 1


def test_bad_input_table_is_large_enough():
    assert len(BAD_INPUT) >= 63
