"""The ``dpnlab`` command line: exit codes, error lines, and that bad input creates no MLflow run.

An unknown algo/task/init name gets Hydra's message listing the options;
impossible values (η ≤ 0, n_dof < 1, memory smaller than a minibatch, negative counts, a
missing or corrupt demo file, a demo file of another task or action count) get one line
naming the key or file, exit code 2, and no MLflow run is created.

Every command runs in its own temporary working directory, whose default store is
``<cwd>/runs/mlflow.db``. The many bad-value cases call :func:`dpnlab.cli.main` in-process
(what the console script returns is ``sys.exit(main())``), which saves the ~2-5 s of imports
per case; a subset runs the real console script in a subprocess too.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import cli_env, error_lines, run_cli, run_count

SMOKE = ["experiment=smoke"]


def run_inproc(args: list[str], cwd: Path, capsys) -> SimpleNamespace:
    """``dpnlab.cli.main(args)`` in ``cwd``; returns returncode/stdout/stderr like subprocess."""
    from dpnlab.cli import main
    root = logging.getLogger()
    handlers, level, old = list(root.handlers), root.level, os.getcwd()
    capsys.readouterr()
    os.chdir(cwd)
    try:
        code = main(list(map(str, args)))
    finally:
        os.chdir(old)
        for h in root.handlers[:]:   # Hydra's job logging: drop its handlers (they hold captured streams)
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)
    out = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)


def assert_input_error(proc, cwd: Path, *needles: str) -> str:
    """exit 2, exactly one stderr line ``dpnlab: error: ...`` containing every needle, no run."""
    lines = error_lines(proc.stderr)
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert line.startswith("dpnlab: error: "), line
    for n in needles:
        assert n in line, (n, line)
    assert run_count(cwd / "runs" / "mlflow.db") == 0
    assert not list(cwd.rglob("checkpoint.pt"))
    return line


# ------------------------------------------------------------------------- impossible values
@pytest.mark.parametrize("override, needles", [
    ("eta=0", ["eta", "> 0"]),
    ("eta=-1", ["eta", "> 0"]),
    ("eta=inf", ["eta", "finite"]),           # used to pass validation and fail later, with a FAILED run
    ("learn.lr=inf", ["learn.lr", "finite"]),
    ("task.n_dof=0", ["task.n_dof"]),
    ("learn.memory=4", ["learn.memory", "learn.batch_size"]),        # smoke: batch_size 8
    ("learn.episodes=-1", ["learn.episodes"]),
    ("learn.epochs=0", ["learn.epochs"]),
    ("learn.steps=0", ["learn.steps"]),
    ("learn.gamma=1.5", ["learn.gamma"]),
    ("iterations=0", ["iterations"]),
    ("seed=abc", ["seed"]),
    ("+learn.foo=1", ["learn.foo"]),          # appended unknown key: caught by the structured config
])
def test_impossible_value_is_one_line_exit_2_no_run(tmp_path, capsys, override, needles):
    proc = run_inproc(["train", *SMOKE, override], tmp_path, capsys)
    assert_input_error(proc, tmp_path, *needles)


@pytest.mark.parametrize("override, needle", [("eta=0", "eta"), ("task.n_dof=0", "task.n_dof")])
def test_console_script_impossible_value(tmp_path, override, needle):
    """The same through the installed console script: the process's own exit code and stderr."""
    proc = run_cli(["train", *SMOKE, override], cwd=tmp_path)
    assert_input_error(proc, tmp_path, needle)


# ------------------------------------------------------------------------- Hydra's own errors
def test_unknown_key_is_hydra_error_exit_2(tmp_path):
    proc = run_cli(["train", *SMOKE, "learn.foo=1"], cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "learn.foo" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert run_count(tmp_path / "runs" / "mlflow.db") == 0


@pytest.mark.parametrize("group, options", [
    ("algo", ["dqn", "dueling_dqn", "dpn", "ddpn", "supervised", "random"]),
    ("task", ["reacher"]),
    ("init", ["none", "demo"]),
])
def test_unknown_group_option_lists_the_options(tmp_path, group, options):
    proc = run_cli(["train", *SMOKE, f"{group}=foo"], cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert f"{group}/foo" in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("dpnlab: error: "), proc.stderr   # one line, with the options
    listed = lines[0].split(f"Available options in '{group}': ", 1)
    assert len(listed) == 2, proc.stderr
    names = {name.strip() for name in listed[1].split(",")}
    assert set(options) <= names, names
    assert "Traceback" not in proc.stderr
    assert run_count(tmp_path / "runs" / "mlflow.db") == 0


@pytest.mark.parametrize("how", ["console_script", "python_m"])
def test_sweep_of_only_invalid_values_fails_without_runs(tmp_path, how):
    args = ["sweep", *SMOKE, "eta=0,-1"]
    if how == "console_script":
        proc = run_cli(args, cwd=tmp_path)
    else:   # `python -m dpnlab.cli` loads the module twice (__main__ and dpnlab.cli)
        proc = subprocess.run([sys.executable, "-m", "dpnlab.cli", *args], cwd=tmp_path, env=cli_env(),
                              capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "invalid" in proc.stdout
    assert run_count(tmp_path / "runs" / "mlflow.db") == 0


# ------------------------------------------------------------------------- commands
def test_no_arguments_prints_usage_exit_2(tmp_path):
    proc = run_cli([], cwd=tmp_path)
    assert proc.returncode == 2
    out = proc.stdout + proc.stderr
    assert "usage: dpnlab" in out
    for cmd in ("train", "sweep", "demo", "ui"):
        assert cmd in out


def test_unknown_command_exit_2(tmp_path):
    proc = run_cli(["frobnicate"], cwd=tmp_path)
    assert proc.returncode == 2
    assert error_lines(proc.stderr)[0] == "dpnlab: error: unknown command 'frobnicate'"
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------------- demo files
@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    """A real 5-DOF demo file (smoke: L=20), a 3-DOF one, and broken variants of the first."""
    d = tmp_path_factory.mktemp("demos")
    good, three = d / "d.npz", d / "d3.npz"
    p5 = run_cli(["demo", "task=reacher", *SMOKE, f"demo.out={good}"], cwd=d)
    assert p5.returncode == 0, p5.stderr
    p3 = run_cli(["demo", "task=reacher", *SMOKE, "task.n_dof=3", f"demo.out={three}"], cwd=d)
    assert p3.returncode == 0, p3.stderr
    assert str(three) in p3.stdout
    raw = good.read_bytes()
    (d / "half.npz").write_bytes(raw[: len(raw) // 2])
    (d / "random.npz").write_bytes(np.random.default_rng(0).bytes(4096))
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    other = dict(arrays, meta=np.array(json.dumps({**meta, "env_id": "dpnlab/Handkerchief-v0"})))
    np.savez(d / "other_env.npz", **other)
    rewards = arrays["rewards"].copy()
    rewards[3] = np.nan
    np.savez(d / "nan.npz", **dict(arrays, rewards=rewards))
    np.savez(d / "no_rewards.npz", **{k: v for k, v in arrays.items() if k != "rewards"})
    return d


def test_demo_writes_a_valid_file(demo_files):
    with np.load(demo_files / "d.npz") as z:
        meta = json.loads(str(z["meta"]))
        assert z["obs"].shape == (20, 84, 84, 1) and z["obs"].dtype == np.uint8
        assert z["next_obs"].shape == z["obs"].shape
        assert z["actions"].shape == (20,) and z["actions"].max() < 25
        assert np.isfinite(z["rewards"]).all() and (z["rewards"] <= 0).all()   # reward −(|x−.683|+|y|)
    assert meta["env_id"] == "dpnlab/Reacher-v0"
    assert meta["n_actions"] == 25
    with np.load(demo_files / "d3.npz") as z:
        assert json.loads(str(z["meta"]))["n_actions"] == 15


def test_train_accepts_a_recorded_demo_file(tmp_path, demo_files):
    proc = run_cli(["train", *SMOKE, "init=demo", f"init.demo_file={demo_files / 'd.npz'}"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert run_count(tmp_path / "runs" / "mlflow.db") == 1


@pytest.mark.parametrize("name, needles", [
    ("missing.npz", ["not found"]),
    ("random.npz", ["corrupt"]),
    ("half.npz", ["truncated"]),
    ("d3.npz", ["15 actions", "25"]),              # recorded with n_dof=3, used with n_dof=5
    ("other_env.npz", ["Handkerchief", "Reacher"]),
    ("nan.npz", ["rewards", "NaN"]),
    ("no_rewards.npz", ["rewards"]),
])
def test_bad_demo_file_is_one_line_exit_2_no_run(tmp_path, capsys, demo_files, name, needles):
    path = demo_files / name
    proc = run_inproc(["train", *SMOKE, "task.n_dof=5", "init=demo", f"init.demo_file={path}"], tmp_path, capsys)
    assert_input_error(proc, tmp_path, str(path), *needles)


def test_console_script_demo_of_other_action_count(tmp_path, demo_files):
    path = demo_files / "d3.npz"
    proc = run_cli(["train", *SMOKE, "init=demo", f"init.demo_file={path}"], cwd=tmp_path)
    assert_input_error(proc, tmp_path, str(path), "15 actions")


# ------------------------------------------------------------------------- checked before Hydra starts
@pytest.mark.parametrize("args, needles", [
    (["train", *SMOKE, "seeds=3"], ["seeds", "seeds=[0,1,2]", "seed=3"]),                     # was a TypeError
    (["sweep", *SMOKE, "learn.memory=4", "eta=1,2"], ["learn.memory", "learn.batch_size"]),   # every job invalid
    (["sweep", *SMOKE, "learn.memory=4", "algo=dpn,ddpn"], ["learn.memory"]),                 # a group swept
    (["sweep", *SMOKE, "learn.memory=4", "eta=interval(0.1,1)"], ["learn.memory"]),           # not enumerable
    (["sweep", "experiment=tune_eta", "hydra.sweeper.n_trials=0"], ["hydra.sweeper.n_trials", ">= 1"]),
    (["sweep", "experiment=tune_eta", "hydra.sweeper.n_trials=-2"], ["hydra.sweeper.n_trials"]),
])
def test_bad_fixed_value_is_one_line_before_any_dir(tmp_path, capsys, args, needles):
    """A fixed value that no job can run with is the command's error: one line naming the key,
    exit 2, and no sweep dir, run dir or MLflow store (was: every job run as "invalid", exit 1,
    a sweep dir left behind)."""
    proc = run_inproc(args, tmp_path, capsys)
    assert_input_error(proc, tmp_path, *needles)
    assert not (tmp_path / "runs").exists() and not list(tmp_path.rglob(".hydra"))


def test_preflight_leaves_a_bad_swept_value_to_its_job():
    """A swept value that only some jobs have (eta=1,-1) is not the sweep's error: the bad job is
    listed as invalid in the table (tests/test_report.py), the others run."""
    from dpnlab.cli import check_overrides
    assert check_overrides([*SMOKE, "eta=1,-1"], multirun=True) is None
    assert check_overrides([*SMOKE, "eta=0,-1"], multirun=True) is None   # each job's own bad value
    assert check_overrides([*SMOKE, "learn.memory=10", "learn.batch_size=8,16"], multirun=True) is None
    assert "learn.memory" in check_overrides([*SMOKE, "learn.memory=4", "seed=0,1"], multirun=True)
    assert check_overrides([*SMOKE, "threads=${hydra:launcher.cpus_per_task}"]) is None   # only the job knows


def test_version(tmp_path, capsys):
    from importlib.metadata import version
    proc = run_inproc(["--version"], tmp_path, capsys)
    assert proc.returncode == 0 and proc.stdout.strip() == f"dpnlab {version('dpnlab')}"
    assert not (tmp_path / "runs").exists()


def test_demo_log_dir_is_named_as_a_demo(demo_files):
    """`dpnlab demo` keeps its log in a dir named after the demo, not `<time>-reacher-ddpn-s0`
    (the name of a training run's dir)."""
    dirs = [p for p in (demo_files / "runs" / "hydra").glob("*/*") if p.is_dir()]
    assert dirs and all(d.name.endswith("-demo-reacher-scripted") for d in dirs), [d.name for d in dirs]
    assert all((d / "demo.log").is_file() and not list(d.rglob("checkpoint.pt")) for d in dirs)
