"""MLflow tracking of ``dpnlab train`` and ``dpnlab sweep``: params, metrics, tags, artifacts.

One working directory per module (so one ~15 s sqlite migration): its default store is
``<ws>/runs/mlflow.db``. Each command logs to its own MLflow experiment
(``tracking.experiment=...``) so the tests can count runs per command.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest
import yaml
from conftest import REPO, run_cli

SMOKE = ["experiment=smoke", "threads=1"]
METRICS = ("train/avg_reward", "eval/avg_reward", "bellman_error", "loss", "policy_kl", "entropy",
           "time/env_s", "time/update_s")
SMOKE_STEPS = [10, 20]   # smoke: 2 iterations x 2 episodes x 5 steps


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("ws").resolve()


@pytest.fixture(scope="module")
def client(ws, single):   # after `single`: the store exists and is migrated
    from mlflow.tracking import MlflowClient
    return MlflowClient(f"sqlite:///{ws / 'runs' / 'mlflow.db'}")


def runs_of(client, experiment: str):
    exp = client.get_experiment_by_name(experiment)
    assert exp is not None, f"no experiment {experiment!r}"
    runs = client.search_runs([exp.experiment_id], max_results=100)
    return [r for r in runs if r.data.tags.get("dpnlab.kind") != "sweep"]   # not a sweep's parent run


@pytest.fixture(scope="module")
def single(ws):
    proc = run_cli(["train", *SMOKE, "tracking.experiment=single"], cwd=ws)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def single_run(client, single):
    runs = runs_of(client, "single")
    assert len(runs) == 1
    return runs[0]


# ------------------------------------------------------------------------------ one run
def test_train_creates_one_finished_run(single, single_run, ws):
    assert single_run.info.status == "FINISHED"
    assert single_run.data.tags.get("status") == "finished"
    # the CLI tells the user where the run is
    assert single_run.info.run_id in single.stdout
    assert str(ws / "runs" / "mlflow.db") in single.stdout.replace("\n", "")


def test_params_are_the_flattened_resolved_config(single_run):
    p = single_run.data.params
    assert float(p["eta"]) == 1.0
    assert int(p["seed"]) == 0
    assert int(p["iterations"]) == 2
    assert int(p["learn.episodes"]) == 2
    assert int(p["learn.steps"]) == 5
    assert int(p["learn.memory"]) == 40
    assert int(p["learn.epochs"]) == 2
    assert int(p["learn.batch_size"]) == 8
    assert float(p["learn.gamma"]) == 0.99
    assert p["algo.name"] == "ddpn"
    assert p["algo.family"] == "dpn"
    assert p["algo.dueling"] == "True"
    assert p["task.name"] == "reacher"
    assert int(p["task.n_dof"]) == 5
    assert p["init.name"] == "none"
    assert p["tracking.experiment"] == "single"
    assert not any(k.startswith("hydra") for k in p)


def test_metrics_one_value_per_iteration_at_samples_so_far(client, single_run):
    rid = single_run.info.run_id
    for name in METRICS:
        hist = sorted(client.get_metric_history(rid, name), key=lambda m: m.step)
        assert [m.step for m in hist] == SMOKE_STEPS, name
        assert all(m.value == m.value for m in hist), f"{name} has NaN"      # not NaN
    train = [m.value for m in client.get_metric_history(rid, "train/avg_reward")]
    assert all(-3.0 < v <= 0.0 for v in train)       # reward −(|x−0.683|+|y|) per step, arm of length 1
    for name in ("bellman_error", "policy_kl", "time/env_s", "time/update_s"):
        assert all(m.value >= 0 for m in client.get_metric_history(rid, name)), name
    assert all(m.value > 0 for m in client.get_metric_history(rid, "time/update_s"))
    # entropy of a policy over 25 actions lies in [0, ln 25]
    assert all(0 <= m.value <= 3.2189 + 1e-6 for m in client.get_metric_history(rid, "entropy"))


def test_metrics_are_batched_per_iteration(client, single_run):
    """One log_batch per iteration: all metrics of a step carry one timestamp."""
    rid = single_run.info.run_id
    for step in SMOKE_STEPS:
        stamps = {m.timestamp for name in METRICS for m in client.get_metric_history(rid, name) if m.step == step}
        assert len(stamps) == 1, (step, stamps)


def test_tags_git_commit_and_overrides(single_run):
    tags = single_run.data.tags
    commit = tags.get("git_commit") or tags.get("mlflow.source.git.commit")
    assert commit and re.fullmatch(r"[0-9a-f]{40}", commit), commit
    # the commit of the dpnlab source tree (not of the working dir, which is not a repo here)
    assert subprocess.run(["git", "cat-file", "-e", f"{commit}^{{commit}}"], cwd=REPO).returncode == 0
    assert tags.get("mlflow.source.git.commit") == commit
    overrides = tags["overrides"].split()
    assert "experiment=smoke" in overrides
    assert "tracking.experiment=single" in overrides
    assert "sweep_id" not in tags
    assert tags.get("algo") == "ddpn" and tags.get("task") == "reacher"


def test_artifacts_hydra_config_and_checkpoint(client, single_run, ws, tmp_path):
    from dpnlab.seed_run import read_checkpoint

    rid = single_run.info.run_id
    uri = single_run.info.artifact_uri
    assert uri.startswith("file://")
    art = Path(unquote(urlparse(uri).path))
    assert art.is_absolute()
    assert art.resolve().is_relative_to(ws / "runs"), art
    top = {a.path for a in client.list_artifacts(rid)}
    assert {".hydra", "checkpoints"} <= top, top
    hydra_files = {a.path for a in client.list_artifacts(rid, ".hydra")}
    assert ".hydra/config.yaml" in hydra_files and ".hydra/overrides.yaml" in hydra_files
    ckpts = {a.path for a in client.list_artifacts(rid, "checkpoints")}
    assert "checkpoints/checkpoint.pt" in ckpts

    cfg = yaml.safe_load((art / ".hydra" / "config.yaml").read_text())
    assert cfg["learn"]["episodes"] == 2 and cfg["algo"]["name"] == "ddpn" and cfg["iterations"] == 2
    state = read_checkpoint(art / "checkpoints" / "checkpoint.pt")
    assert state["run_id"] == rid
    assert state["loop"]["iteration"] == 2 and state["loop"]["samples"] == 20
    assert state["memory"]["actions"].shape == (20,)       # memory E=40 holds all 20 transitions
    assert state["n_actions"] == 25


# ------------------------------------------------------------------------------ sweeps
def _check_sweep(client, proc, experiment: str):
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = runs_of(client, experiment)
    assert len(runs) == 2
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert sorted(int(r.data.params["seed"]) for r in runs) == [0, 1]
    sweep_ids = {r.data.tags.get("sweep_id") for r in runs}
    assert len(sweep_ids) == 1 and None not in sweep_ids and "" not in sweep_ids
    assert sorted(r.data.tags.get("job_num") for r in runs) == ["0", "1"]
    # the summary table at the end of the sweep: one finished row per job
    assert "sweep summary (2 jobs)" in proc.stdout
    assert proc.stdout.count("finished") >= 2
    return sweep_ids.pop()


@pytest.fixture(scope="module")
def basic_sweep(ws, client):
    proc = run_cli(["sweep", *SMOKE, "seed=0,1", "tracking.experiment=sweep"], cwd=ws)
    return _check_sweep(client, proc, "sweep")


def test_sweep_two_runs_share_a_sweep_id(basic_sweep, client):
    runs = runs_of(client, "sweep")
    # seeds 0 and 1 learn different things: the two runs are not copies of one another
    rewards = {r.data.params["seed"]: r.data.metrics["train/avg_reward"] for r in runs}
    assert rewards["0"] != rewards["1"]


def test_joblib_sweep_two_finished_runs(ws, client, basic_sweep):
    proc = run_cli(["sweep", *SMOKE, "seed=0,1", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
                    "tracking.experiment=joblib"], cwd=ws)
    sweep_id = _check_sweep(client, proc, "joblib")
    assert sweep_id != basic_sweep
