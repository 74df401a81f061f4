"""dpnlab among the tools people already use: the bare ``mlflow ui``, a user's own
``tasks.py`` and ``conf/``, the envs from any gymnasium client (and Stable-Baselines3), η
searched by hydra-optuna-sweeper, and a terminal free of library log lines.

One smoke training (module fixture) serves the first four tests: it runs in a folder that holds
its own ``tasks.py`` (raising ImportError) and ``conf/`` package, on ``sys.path`` as with
``python -m`` or Jupyter, so that a dpnlab import of a generic ``tasks``/``conf`` would fail it.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml
from conftest import REPO, cli_env, dpnlab_command, run_cli, wait_healthy

SMOKE = ["train", "experiment=smoke", "threads=1", "iterations=1"]
MLFLOW_INFO = "Creating initial MLflow database tables"


# ------------------------------------------------------------------ one smoke run, shadowed
@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> dict:
    """A smoke run from a folder with a user's ``tasks.py`` and ``conf/``: its result."""
    home = tmp_path_factory.mktemp("user_project")
    (home / "tasks.py").write_text('raise ImportError("the user\'s own tasks.py was imported")\n')
    (home / "conf").mkdir()
    (home / "conf" / "__init__.py").write_text('raise ImportError("the user\'s own conf/ was imported")\n')
    (home / "conf" / "config.yaml").write_text("seed: this is not dpnlab's config\n")
    env = cli_env() | {"PYTHONPATH": str(home),   # the cwd first on sys.path, as `python -m` / Jupyter put it
                       "DPNLAB_CACHE_DIR": "off"}   # MLflow migrates the fresh store: its INFO lines are the witness
    proc = subprocess.run([*dpnlab_command(), *SMOKE], cwd=home, env=env, capture_output=True, text=True,
                          timeout=900)
    return {"home": home, "proc": proc, "terminal": proc.stdout + proc.stderr}


def test_smoke_run_beside_a_users_tasks_py_and_conf(smoke):
    proc = smoke["proc"]
    assert proc.returncode == 0, smoke["terminal"][-3000:]
    assert "the user's own" not in smoke["terminal"]
    summaries = list((smoke["home"] / "runs" / "hydra").rglob("summary.json"))
    assert len(summaries) == 1 and json.loads(summaries[0].read_text())["status"] == "finished"


def test_terminal_shows_no_mlflow_info_while_the_log_file_has_it(smoke):
    assert smoke["proc"].returncode == 0, smoke["terminal"][-3000:]
    assert MLFLOW_INFO not in smoke["terminal"]
    assert "alembic" not in smoke["terminal"]
    assert "iteration 1/1" in smoke["terminal"]            # dpnlab's own lines are still there
    logs = list((smoke["home"] / "runs" / "hydra").rglob("train.log"))
    assert len(logs) == 1
    assert MLFLOW_INFO in logs[0].read_text()


def test_run_footer_names_the_bare_mlflow_ui(smoke):
    assert f"cd {smoke['home'].resolve() / 'runs'} && mlflow ui" in re.sub(r"\s*\n\s*", " ", smoke["terminal"])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _raw(url: str, body: dict | None = None) -> bytes:
    """GET ``url`` (POST ``body`` as JSON when given): the response body."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method="GET" if body is None else "POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return r.read()


def _json(url: str, body: dict | None = None) -> dict:
    return json.loads(_raw(url, body))


def test_bare_mlflow_ui_in_runs_serves_runs_metrics_and_artifacts(smoke):
    """README and docs/usage.md: ``cd runs && mlflow ui``. Only the port is chosen (and the job runner left off,
    which changes nothing about the store it opens: ./mlflow.db)."""
    assert smoke["proc"].returncode == 0, smoke["terminal"][-3000:]
    runs = smoke["home"] / "runs"
    port = free_port()
    env = cli_env() | {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    mlflow = Path(sys.executable).parent / "mlflow"
    proc = subprocess.Popen([str(mlflow), "ui", "--host", "127.0.0.1", "--port", str(port)], cwd=runs, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(proc, base, 600, poll=1)   # minutes on a loaded 2-core machine
        exps = _json(f"{base}/api/2.0/mlflow/experiments/search", {"max_results": 50})["experiments"]
        smoke_exp = [e for e in exps if e["name"] == "smoke"]
        assert smoke_exp, exps
        found = _json(f"{base}/api/2.0/mlflow/runs/search", {"experiment_ids": [smoke_exp[0]["experiment_id"]]})
        assert len(found["runs"]) == 1
        run_id = found["runs"][0]["info"]["run_id"]
        q = urllib.parse.urlencode({"run_id": run_id, "metric_key": "train/avg_reward"})
        history = _json(f"{base}/api/2.0/mlflow/metrics/get-history?{q}")["metrics"]
        assert len(history) == 1 and history[0]["step"] > 0
        listing = _json(f"{base}/api/2.0/mlflow/artifacts/list?" + urllib.parse.urlencode(
            {"run_id": run_id, "path": "figures"}))
        assert [f["path"] for f in listing["files"]] == ["figures/rollout.png"]
        q = urllib.parse.urlencode({"path": "figures/rollout.png", "run_uuid": run_id})
        png = _raw(f"{base}/get-artifact?{q}")
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        os.killpg(proc.pid, signal.SIGTERM)       # the server and its uvicorn workers
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


# ------------------------------------------------------------------ the envs from gymnasium
ENV_IDS = ["dpnlab/Reacher-v0", "dpnlab/Handkerchief-v0", "dpnlab/TShirt-v0"]

ENV_SCRIPT = textwrap.dedent("""
    import sys
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    env_id, kwargs = sys.argv[1], ({"n_dof": 5} if "Reacher" in sys.argv[1] else {})
    # make_vec first: forked workers cannot render once this process has an EGL context
    vec = gym.make_vec("dpnlab_tasks:" + env_id, num_envs=2, vectorization_mode="async",
                       render_mode="rgb_array", **kwargs)
    obs, _ = vec.reset(seed=0)
    assert obs.shape[0] == 2 and obs.dtype.name == "uint8", obs.shape
    for _ in range(2):
        obs, reward, term, trunc, _ = vec.step(vec.action_space.sample())
    assert reward.shape == (2,)
    frames = vec.render()
    assert len(frames) == 2 and frames[0].ndim == 3 and frames[0].shape[2] == 3
    vec.close()
    env = gym.make("dpnlab_tasks:" + env_id, render_mode="rgb_array", **kwargs)
    assert env.spec.id == env_id
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    for _ in range(2):
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and isinstance(reward, float)
    frame = env.render()
    assert frame.dtype.name == "uint8" and frame.shape[2] == 3
    env.close()
    print("ok", env_id)
""")


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_make_make_vec_and_check_env(env_id, tmp_path):
    """A plain gymnasium client in its own process: the ``module:id`` form of ``gym.make``
    (no dpnlab import), ``make_vec`` with async workers, ``rgb_array`` and the env checker."""
    env = cli_env() | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run([sys.executable, "-c", ENV_SCRIPT, env_id], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0 and f"ok {env_id}" in proc.stdout, proc.stderr[-3000:]


def test_reacher_human_render_mode_draws_without_a_display():
    import dpnlab_tasks  # noqa: F401  (registers the ids)
    import gymnasium as gym
    pytest.importorskip("matplotlib")
    import matplotlib
    matplotlib.use("Agg", force=True)
    env = gym.make("dpnlab/Reacher-v0", n_dof=3, render_mode="human")
    env.reset(seed=0)
    env.step(0)
    assert env.render() is None                    # human mode draws, returns nothing
    assert env.unwrapped._window is not None
    env.close()
    assert env.unwrapped._window is None


def _docs_block(page: str, title: str) -> str:
    """The first ```python block of the section ``title`` of ``docs/<page>``."""
    text = (REPO / "docs" / page).read_text()
    section = text.split(f"## {title}", 1)[1]
    return section.split("```python", 1)[1].split("```", 1)[0]


@pytest.mark.skipif(importlib.util.find_spec("stable_baselines3") is None,
                    reason="stable-baselines3 not installed (pip install -e '.[bench]')")
def test_the_documented_stable_baselines3_example_runs(tmp_path):
    """docs/tasks.md's SB3 example, verbatim: a DQN with a CNN policy on the reacher."""
    code = _docs_block("tasks.md", "Using the envs elsewhere")
    assert "stable_baselines3" in code and "dpnlab/Reacher-v0" in code
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=cli_env(),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "mean reward" in proc.stdout


# ------------------------------------------------------------------ η searched with Optuna
@pytest.mark.skipif(importlib.util.find_spec("hydra_plugins.hydra_optuna_sweeper") is None,
                    reason="hydra-optuna-sweeper not installed")
def test_optuna_sweep_of_three_smoke_trials_records_child_runs_and_a_best_eta(tmp_path):
    """The documented command ``dpnlab sweep hydra/sweeper=optuna experiment=tune_eta`` (the preset,
    storage and all) at the smoke budget, 3 trials."""
    budget = ["iterations=1", "learn.episodes=1", "learn.steps=5", "learn.memory=40", "learn.epochs=1",
              "learn.target_updates=1", "learn.batch_size=8", "task.experiment=smoke", "threads=1"]
    proc = run_cli(["sweep", "hydra/sweeper=optuna", "experiment=tune_eta", "hydra.sweeper.n_trials=3",
                    "hydra.sweeper.study_name=t",
                    *budget], cwd=tmp_path, timeout=1200)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    results = list((tmp_path / "runs" / "sweeps").rglob("optimization_results.yaml"))
    assert len(results) == 1
    best = yaml.safe_load(results[0].read_text())
    assert 0.01 <= best["best_params"]["eta"] <= 20 and isinstance(best["best_value"], float)
    con = sqlite3.connect(tmp_path / "runs" / "mlflow.db")
    try:
        parents = [r[0] for r in con.execute("select run_uuid from tags where key='dpnlab.kind' and value='sweep'")]
        children = con.execute("select run_uuid, value from tags where key='mlflow.parentRunId'").fetchall()
        etas = con.execute("select p.value from params p join tags t on p.run_uuid = t.run_uuid "
                           "where p.key = 'eta' and t.key = 'mlflow.parentRunId'").fetchall()
    finally:
        con.close()
    assert len(parents) == 1, parents
    assert len(children) == 3 and {v for _, v in children} == {parents[0]}
    assert len({e for (e,) in etas}) == 3                      # three different η, drawn by TPE
    study = sqlite3.connect(tmp_path / "runs" / "optuna.db")
    try:
        states = study.execute("select t.state from trials t join studies s on t.study_id = s.study_id "
                               "where s.study_name = 't'").fetchall()
    finally:
        study.close()
    assert [s for (s,) in states] == ["COMPLETE"] * 3          # resumable: the study is in runs/optuna.db


# ------------------------------------------------------------------ -v: more on the terminal
def test_v_flag_lets_every_logger_through_to_the_terminal(tmp_path):
    """``-v`` sets the terminal filter of the job logging to pass every logger (the job log
    file gets everything either way); also after an option such as ``--cfg hydra``."""
    proc = run_cli(["train", "-v", "experiment=smoke", "--cfg", "hydra"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    job_logging = yaml.safe_load(proc.stdout)["hydra"]["job_logging"]
    assert job_logging["filters"]["terminal"]["everything"] is True
    assert job_logging["handlers"]["console"]["filters"] == ["terminal"]
    plain = yaml.safe_load(run_cli(["train", "experiment=smoke", "--cfg", "hydra"], cwd=tmp_path).stdout)
    assert plain["hydra"]["job_logging"]["filters"]["terminal"]["everything"] is False
