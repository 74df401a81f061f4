"""The branch table's tooling: ``keep_checkpoints`` (a checkpoint per iteration), ``dpnlab train
branch=<checkpoint>`` (a new run from a checkpoint, with learning keys changed) and ``dpnlab
branches <source>`` (the table of what each branch did).

One smoke source run (2 iterations of 10 samples, 2 target updates each) is trained once for
the module with ``keep_checkpoints=true``; the branches start from its ``checkpoint-1.pt``.
The commands run in-process through :func:`dpnlab.cli.main` (what the console script calls).
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import pytest
from conftest import error_lines, run_count
from mlflow.tracking import MlflowClient

SMOKE = ["experiment=smoke", "threads=1"]


def cli(args: list[str], cwd: Path) -> SimpleNamespace:
    """``dpnlab <args>`` in ``cwd``, in-process: exit code, stdout, stderr."""
    from dpnlab.cli import main
    root = logging.getLogger()
    handlers, level, here = list(root.handlers), root.level, os.getcwd()
    out, err = io.StringIO(), io.StringIO()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(list(map(str, args)))
    finally:
        os.chdir(here)
        for h in root.handlers[:]:   # Hydra's job logging: drop its handlers (they hold the streams)
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def steps(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    return sorted((m.step, m.value) for m in client.get_metric_history(run_id, key))


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> SimpleNamespace:
    """The smoke source run, trained in-process as ``dpnlab train`` does, keeping its checkpoints."""
    from dpnlab.commands.train import train
    from dpnlab.config import compose
    from dpnlab.store.tracking import resolve_uri
    cwd = tmp_path_factory.mktemp("branch")
    here = os.getcwd()
    os.chdir(cwd)
    try:
        cfg = compose([*SMOKE, "keep_checkpoints=true"])
        cfg.tracking.uri = resolve_uri(cfg.tracking.uri)
        summary = train(cfg, out_dir=cwd / "runs" / "src")
    finally:
        os.chdir(here)
    db = cwd / "runs" / "mlflow.db"
    return SimpleNamespace(cwd=cwd, dir=cwd / "runs" / "src", run_id=summary["run_id"], db=db,
                           client=MlflowClient(f"sqlite:///{db}"))


@pytest.fixture(scope="module")
def branched(source) -> dict[str, str]:
    """Two branches from checkpoint-1: learn.lr=1e-3, and one without a change (the control)."""
    ids = {}
    for name, change in (("lr", ["learn.lr=1e-3"]), ("none", [])):
        before = {r.info.run_id for r in source.client.search_runs(_experiments(source.client))}
        res = cli(["train", f"branch={source.dir / 'checkpoint-1.pt'}", "iterations=2", "threads=1", *change],
                  source.cwd)
        assert res.returncode == 0, res.stderr[-3000:]
        (ids[name],) = {r.info.run_id for r in source.client.search_runs(_experiments(source.client))} - before
    return ids


def _experiments(client: MlflowClient) -> list[str]:
    return [e.experiment_id for e in client.search_experiments()]


# ------------------------------------------------------------------------- keep_checkpoints
def test_keep_checkpoints_leaves_one_loadable_checkpoint_per_completed_iteration(source):
    from dpnlab.seed_run import read_checkpoint
    kept = sorted(p.name for p in source.dir.glob("checkpoint*.pt"))
    assert kept == ["checkpoint-1.pt", "checkpoint-2.pt", "checkpoint.pt"]
    assert not list(source.dir.glob("*.tmp"))
    one, two = read_checkpoint(source.dir / "checkpoint-1.pt"), read_checkpoint(source.dir / "checkpoint-2.pt")
    assert (one["loop"]["iteration"], one["loop"]["samples"]) == (1, 10)
    assert (two["loop"]["iteration"], two["loop"]["samples"]) == (2, 20)
    assert one["agent"]["target_updates"] == 2 and one["run_id"] == source.run_id
    # the last one is the run's checkpoint.pt itself (a hard link or a whole copy of it)
    assert (source.dir / "checkpoint-2.pt").read_bytes() == (source.dir / "checkpoint.pt").read_bytes()


# ------------------------------------------------------------------------- train branch=
def test_a_branch_is_a_new_finished_run_that_continues_the_sources_counters(source, branched):
    c = source.client
    run = c.get_run(branched["lr"])
    assert run.info.status == "FINISHED" and run.info.run_id != source.run_id
    tags = run.data.tags
    assert (tags["dpnlab.branch_of"], tags["dpnlab.branch_iteration"], tags["dpnlab.kind"]) == \
        (source.run_id, "1", "branch")
    assert run.data.params["learn.lr"] == "0.001" and c.get_run(source.run_id).data.params["learn.lr"] == "0.0001"
    assert Path(tags["out_dir"]) != source.dir.resolve()
    # metrics at the source's sample counter (10 after iteration 1), diagnostics at its target updates (2 so far)
    assert [s for s, _ in steps(c, branched["lr"], "train/avg_reward")] == [20]
    assert [s for s, _ in steps(c, branched["lr"], "update/out_max")] == [3, 4]
    assert [s for s, _ in steps(c, source.run_id, "train/avg_reward")] == [10, 20]   # the source untouched


def test_a_branch_without_a_change_repeats_the_sources_next_iteration_exactly(source, branched):
    """Agent, memory, RNG streams and counters are the checkpoint's: no change, the same numbers;
    and the learning rate given is the one the optimiser steps with (not the checkpoint's)."""
    c = source.client
    for key in ("update/out_max", "update/loss_last", "train/avg_reward", "loss"):
        src = [p for p in steps(c, source.run_id, key) if p[0] > (2 if key.startswith("update/") else 10)]
        assert steps(c, branched["none"], key) == src, key
    assert steps(c, branched["lr"], "update/out_max") != steps(c, branched["none"], "update/out_max")


@pytest.mark.parametrize("given, needles", [
    (["learn.memory=20"], ["learn.memory: cannot be given with branch="]),
    (["eta=0.5"], ["eta: cannot be given with branch=", "η"]),
    (["learn.optimizer=rmsprop"], ["learn.optimizer: cannot be given with branch="]),
    (["experiment=smoke"], ["experiment: cannot be given with branch="]),
    (["seed=3"], ["branch: seed=3 differs from the checkpoint's seed=0"]),
    (["task.n_dof=3"], ["branch: task.n_dof=3 differs from the checkpoint's task.n_dof=5"]),
    (["iterations=1"], ["branch: iterations=1", "completed 1 iteration", "iterations=2"]),
    (["seeds=[0,1]"], ["seeds: cannot be given with branch="]),
    (["resume=SRC"], ["resume: cannot be given with branch="]),
    (["CKPT=checkpoint-7.pt"], ["branch: no checkpoint at", "checkpoint-7.pt"]),
])
def test_a_branch_that_changes_a_fixed_key_or_names_no_checkpoint_is_one_line_and_no_run(source, given, needles):
    target = source.dir / "checkpoint-1.pt"
    if given[0].startswith("CKPT="):
        target, given = source.dir / given[0].split("=")[1], []
    given = [g.replace("SRC", str(source.dir)) for g in given]
    before, hydra = run_count(source.db), set((source.cwd / "runs").rglob("job.json"))
    res = cli(["train", f"branch={target}", "threads=1", *given], source.cwd)
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1, res.stderr[-3000:]
    assert lines[0].startswith("dpnlab: error: ") and all(n in lines[0] for n in needles), lines[0]
    assert run_count(source.db) == before and set((source.cwd / "runs").rglob("job.json")) == hydra


# ------------------------------------------------------------------------- dpnlab branches
def test_the_branch_table_lists_each_variant_with_its_growth_beside_the_source(source, branched, tmp_path):
    res = cli(["branches", source.dir, f"out={tmp_path / 'a'}"], source.cwd)
    assert res.returncode == 0, res.stderr[-3000:]
    table = pd.read_csv(tmp_path / "a" / "branches.csv")
    rows = {r["variant"]: r for r in table.to_dict("records")}
    assert list(table["variant"]) == ["(source: no change)", "(none)", "learn.lr=0.001"]
    assert list(table["run"]) == [source.run_id, branched["none"], branched["lr"]]
    assert set(table["iteration"]) == {1} and set(table["target_updates"]) == {2} and set(table["epochs"]) == {2.0}
    maxabs = [max(abs(a), abs(b)) for (_, a), (_, b) in zip(steps(source.client, branched["lr"], "update/out_min"),
                                                               steps(source.client, branched["lr"], "update/out_max"))]
    assert rows["learn.lr=0.001"]["growth"] == pytest.approx(maxabs[1] / maxabs[0], rel=1e-12)
    assert rows["(none)"]["growth"] == rows["(source: no change)"]["growth"]   # the control equals the source
    assert rows["learn.lr=0.001"]["loss_last"] == steps(source.client, branched["lr"], "update/loss_last")[-1][1]
    assert set(table["diverged"]) == {"no"}
    assert "learn.lr=0.001" in (tmp_path / "a" / "branches.md").read_text()
    again = cli(["branches", source.run_id, f"out={tmp_path / 'b'}"], source.cwd)   # by run id: the same files
    assert again.returncode == 0, again.stderr[-3000:]
    for name in ("branches.csv", "branches.md", "runs.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    archived = pd.read_csv(tmp_path / "a" / "runs.csv")   # the table's runs, as an archive beside it
    assert sorted(archived["run_id"]) == sorted({source.run_id, *branched.values()})
    metrics = pd.read_csv(tmp_path / "a" / "metrics.csv.gz")
    assert set(metrics.loc[metrics["run_id"] == branched["lr"], "key"]) >= {"update/out_max", "update/loss_last"}


def test_growth_of_a_hand_made_store_is_the_geometric_mean_of_consecutive_ratios(tmp_path):
    """max |P| of 2, 4, 8 over three target updates: growth 2.0; the loss first → last and the
    mean epochs as logged; the source row has no target updates in the window."""
    from dpnlab.store.tracking import open_store
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = open_store(uri)
    exp = client.create_experiment("hand", artifact_location=(tmp_path / "art").as_uri())
    src = client.create_run(exp, tags={"status": "finished"}).info.run_id
    client.log_param(src, "learn.lr", "0.0001")
    br = client.create_run(exp, tags={"dpnlab.branch_of": src, "dpnlab.branch_iteration": "3",
                                      "dpnlab.branch_samples": "30", "status": "diverged"}).info.run_id
    client.log_param(br, "learn.lr", "0.001")
    client.log_param(br, "threads", "4")   # bookkeeping: no variant
    for step, (out_max, loss, epochs) in enumerate([(2.0, 0.5, 80), (4.0, 0.25, 60), (8.0, 1.0, 40)], start=7):
        for key, value in (("out_max", out_max), ("out_min", -1.0), ("loss_last", loss), ("epochs", epochs),
                           ("samples", 30 + step)):
            client.log_metric(br, f"update/{key}", value, step=step)
    res = cli(["branches", src, f"tracking.uri={uri}", f"out={tmp_path / 'out'}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    table = pd.read_csv(tmp_path / "out" / "branches.csv")
    branch = table[table["run"] == br].iloc[0]
    assert branch["growth"] == 2.0 and branch["variant"] == "learn.lr=0.001" and branch["iteration"] == 3
    assert (branch["loss_first"], branch["loss_last"], branch["epochs"]) == (0.5, 1.0, 60.0)
    assert (branch["status"], branch["diverged"], branch["target_updates"]) == ("diverged", "yes", 3)
    source_row = table[table["run"] == src].iloc[0]
    assert source_row["target_updates"] == 0 and pd.isna(source_row["growth"])


@pytest.mark.parametrize("args, needle", [
    ([], "branches: give one source run"),
    (["0" * 32], "branches: MLflow run 00000000000000000000000000000000 is not in the store"),
    (["no/such/dir"], "branches: no/such/dir: no such run dir or file"),
    (["SRC", "colour=red"], "colour: unknown key for dpnlab branches"),
])
def test_branches_bad_input_is_one_line_and_writes_nothing(source, args, needle):
    before = sorted((source.cwd / "runs").rglob("branches.csv"))
    res = cli(["branches", *[str(source.run_id) if a == "SRC" else a for a in args]], source.cwd)
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0], res.stderr
    assert sorted((source.cwd / "runs").rglob("branches.csv")) == before


def test_branches_of_a_run_without_any_is_one_line(tmp_path):
    from dpnlab.store.tracking import open_store
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = open_store(uri)
    lone = client.create_run(client.create_experiment("lone", artifact_location=(tmp_path / "a").as_uri()))
    res = cli(["branches", lone.info.run_id, f"tracking.uri={uri}"], tmp_path)
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1 and "no run in" in lines[0] and "dpnlab.branch_of" in lines[0]
    assert not (tmp_path / "runs" / "branches").exists()
