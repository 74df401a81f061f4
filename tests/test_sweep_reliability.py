"""Sweeps that must not lose their own bookkeeping: the parent run, the job table, the sweep's terminal.

* a sweep of seed groups keeps its parent run (``finish_parent`` looked for ``<job>/job.json``,
  a group writes ``<job>/seed<s>/job.json``, and so deleted the parent as "every job invalid");
* an Optuna trial whose job does not finish is FAILED in the study and the study goes on (was:
  ``tell(COMPLETE, nan)`` raised, then ``tell(FAIL, values=[nan])`` raised uncaught: a traceback,
  the other trials never ran, the trial RUNNING in ``runs/optuna.db`` for good); a stopped study
  marks its trial FAILED too; studies are named by their budget;
* the sweep's own library lines (alembic, optuna's storage) go to ``<sweep dir>/multirun.log``,
  not to the terminal;
* a group job that did not finish is listed with its seeds in the sweep table (was: ``seed 0``).

Every CLI call runs in a temporary cwd with its own store (tests/conftest.py).
"""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

from conftest import cli_env, dpnlab_command, run_cli
from mlflow.tracking import MlflowClient

#: what the sweep itself logs through libraries on a fresh store: the log file's, not the terminal's
LIBRARY_LINES = ("setup plugin alembic", "Context impl SQLiteImpl", "Will assume non-transactional DDL",
                 "Running upgrade", "A new study created")
#: the tune_eta preset at a budget of seconds per trial
TINY_TRIAL = ["iterations=1", "learn.episodes=1", "learn.steps=5", "learn.memory=10", "learn.batch_size=8",
              "learn.epochs=1", "learn.target_updates=1", "threads=1"]


def _sweep_dir(cwd: Path) -> Path:
    (d,) = list((cwd / "runs" / "sweeps").glob("*/*"))
    return d


def _trials(cwd: Path) -> dict[str, list[str]]:
    """study name -> its trials' states, from runs/optuna.db."""
    con = sqlite3.connect(cwd / "runs" / "optuna.db")
    try:
        rows = con.execute("select s.study_name, t.state from trials t join studies s on t.study_id = s.study_id "
                           "order by t.number").fetchall()
    finally:
        con.close()
    out: dict[str, list[str]] = {}
    for name, state in rows:
        out.setdefault(name, []).append(state)
    return out


# ------------------------------------------------------------------------------ item 2
def test_sweep_of_seed_groups_keeps_its_parent_run_and_its_terminal_clean(tmp_path):
    p = run_cli(["sweep", "experiment=smoke", "eta=1,2", "seeds=[0,1]", "iterations=1", "threads=1"], tmp_path,
                timeout=900, env={"DPNLAB_CACHE_DIR": "off"})   # MLflow migrates the fresh store (its lines: below)
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    sweep = _sweep_dir(tmp_path)
    parent = json.loads((sweep / "parent.json").read_text())
    assert (sweep / "sweep_table.json").is_file() and (sweep / "sweep_table.md").is_file()
    table = json.loads((sweep / "sweep_table.json").read_text())
    assert [(r["status"], r["seed"]) for r in table] == [("finished", "0,1")] * 2
    client = MlflowClient(parent["tracking_uri"])
    run = client.get_run(parent["run_id"])                       # it exists: not deleted as "no runs"
    assert run.info.status == "FINISHED" and run.data.metrics["jobs_finished"] == 2
    children = client.search_runs([run.info.experiment_id], "tags.`mlflow.parentRunId` != ''")
    assert len(children) == 4 and {c.data.tags["mlflow.parentRunId"] for c in children} == {parent["run_id"]}
    # the sweep's own library lines (the fresh store's migrations) are in its log file only
    for line in LIBRARY_LINES:
        assert line not in p.stdout + p.stderr, line
    log = (sweep / "multirun.log").read_text()
    assert "Context impl SQLiteImpl" in log and "alembic" in log


def test_a_group_job_that_did_not_finish_lists_its_seeds(tmp_path, capsys):
    """The sweep table's row of a failed group job, read from its dir (the job writes the plain
    fallback summary with `seed`'s value when it fails before the group's own summary exists)."""
    from dpnlab.commands.sweep import report_sweep
    job = tmp_path / "sweep" / "0-ddpn-eta1.0-s10_11_12"
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "config.yaml").write_text("algo: {name: ddpn}\neta: 1.0\nseed: 0\nseeds: [10, 11, 12]\n")
    (job / "summary.json").write_text(json.dumps({"algo": "ddpn", "eta": 1.0, "seed": 0, "status": "failed",
                                                  "error": "EnvWorkerError: env 0: its worker process died"}))
    single = tmp_path / "sweep" / "1-ddpn-eta1.0-s4"
    (single / ".hydra").mkdir(parents=True)
    (single / ".hydra" / "config.yaml").write_text("algo: {name: ddpn}\neta: 1.0\nseed: 4\nseeds: null\n")
    (single / "summary.json").write_text(json.dumps({"algo": "ddpn", "eta": 1.0, "seed": 4, "status": "failed"}))
    rows = report_sweep(tmp_path / "sweep")
    assert {r["job"]: r["seed"] for r in rows} == {"0": "10,11,12", "1": 4}
    assert "10,11,12" in capsys.readouterr().out


# ------------------------------------------------------------------------------ item 4
def test_failed_optuna_trials_are_failed_and_the_study_goes_on(tmp_path):
    """Every trial diverges (learn.diverge_above tiny): each is FAILED, all three run, one line
    says there is no best, no traceback; the sweep exits 1 (its jobs did not finish)."""
    p = run_cli(["sweep", "experiment=tune_eta", "hydra.sweeper.n_trials=3", "learn.diverge_above=1e-12",
                 *TINY_TRIAL], tmp_path, timeout=900)
    out = p.stdout + p.stderr
    assert p.returncode == 1, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    trials = _trials(tmp_path)
    (name,) = trials
    assert trials[name] == ["FAIL"] * 3
    assert name == "tune_eta-reacher-5dof-ddpn-none-I1-M1-T5-E10-N1-U1-L300-K20", name   # named by its budget
    sweep = _sweep_dir(tmp_path)
    assert [r["status"] for r in json.loads((sweep / "sweep_table.json").read_text())] == ["diverged"] * 3
    assert not (sweep / "optimization_results.yaml").exists()
    assert "no trial finished" in out
    for line in LIBRARY_LINES:   # optuna's storage and the study's creation: the log file's
        assert line not in out, line
    assert "Will assume non-transactional DDL" in (sweep / "multirun.log").read_text()


def test_study_name_carries_the_budget():
    """Trials of different budgets never share a study (its best η would mix budgets)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    def name(*overrides: str) -> str:
        GlobalHydra.instance().clear()
        try:
            with initialize_config_module(config_module="dpnlab_conf", version_base=None):
                cfg = compose("config", overrides=["experiment=tune_eta", *overrides], return_hydra_config=True)
            return str(OmegaConf.select(cfg, "hydra.sweeper.study_name"))
        finally:
            GlobalHydra.instance().clear()

    base = name()
    assert base == "tune_eta-reacher-5dof-ddpn-none-I16-M5-T30-E450-N2-U80-L300-K20", base
    variants = {name("iterations=3"), name("learn.epochs=3"), name("learn.steps=10"), name("task.n_dof=15"),
                name("init=demo"), name("algo=dpn"), name("task=handkerchief")}
    assert len(variants) == 7 and base not in variants
    assert name("hydra.sweeper.study_name=mine") == "mine"      # a name of one's own is used as given


def test_a_stopped_study_marks_its_trial_failed(tmp_path):
    """SIGTERM during a trial: the trial is FAILED in the study, not RUNNING for good."""
    proc = subprocess.Popen([*dpnlab_command(), "sweep", "experiment=tune_eta", "hydra.sweeper.n_trials=3",
                             *TINY_TRIAL, "iterations=30"], cwd=tmp_path, env=cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not list((tmp_path / "runs" / "sweeps").glob("*/*/0-*/job.json")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 128 + signal.SIGTERM, (out + err)[-3000:]
    (states,) = _trials(tmp_path).values()
    assert states == ["FAIL"], states
    assert "Traceback" not in out + err


def test_job_result_float_is_the_objective_or_an_error():
    """What the Optuna sweeper reads: the final train reward, or a ValueError (FAILED trial) for a
    job that did not finish or has no finite objective; the plugin's warning gets one short line."""
    import math

    import pytest

    from dpnlab.tune import JobResult
    assert float(JobResult({"status": "finished", "train/avg_reward": -0.5})) == -0.5
    for bad in ({"status": "diverged", "error": "loss = 1e9", "train/avg_reward": -0.5},
                {"status": "finished", "train/avg_reward": math.nan}, {"status": "invalid"}):
        with pytest.raises(ValueError):
            float(JobResult(bad))
    assert f"{JobResult({'status': 'diverged', 'error': 'loss = 1e9'})}" == "the trial's job diverged: loss = 1e9"
    assert JobResult({"status": "finished"}) == {"status": "finished"}   # still a plain dict to everyone else
