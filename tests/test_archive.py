"""A report's runs as files (``runs.csv``, ``metrics.csv.gz``) and ``dpnlab import``.

The store behind the committed results does not outlive the machine that trained; these tests
hold that the files a report writes are enough to rebuild it: imported into an empty store,
the same report comes out (summary.csv: the same numbers, a mean at most an ulp apart, as the
seeds are summed in MLflow's run-id order), every run keeps its status, params,
tags and exact metric values, importing twice adds nothing, and bad input is one line, exit 2,
with no store made.
"""

from __future__ import annotations

import gzip

import numpy as np
import pandas as pd
import pytest
from conftest import error_lines, run_cli, run_count
from mlflow.tracking import MlflowClient
from test_report import store, written  # noqa: F401  (the synthetic store and its report)

from dpnlab.commands import import_runs, report
from dpnlab.store import archive, archive_read


@pytest.fixture(scope="module")
def imported(written, tmp_path_factory) -> dict:  # noqa: F811
    """The report's folder imported into a fresh store, and the same report made from that store."""
    tmp = tmp_path_factory.mktemp("imported")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    assert import_runs.main([str(written["out"]), f"tracking.uri={uri}"]) == 0
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp)
        assert report.main([f"tracking.uri={uri}", "report.experiment=synth", f"report.out={tmp / 'rep'}",
                            "report.threshold=-0.65"]) == 0
    return {"uri": uri, "db": tmp / "mlflow.db", "out": tmp / "rep"}


def test_the_report_writes_its_runs_and_every_metric_history(written, store):  # noqa: F811
    runs = pd.read_csv(written["out"] / archive_read.RUNS, dtype=str, keep_default_na=False)
    client = store["client"]
    exp = client.get_experiment_by_name("synth").experiment_id
    assert set(runs["run_id"]) == {r.info.run_id for r in client.search_runs([exp])}   # every run, kept or not
    assert set(runs["experiment"]) == {"synth"}
    killed = runs[runs["params.seed"] == "9"].iloc[0]
    assert (killed["mlflow_status"], killed["tags.status"], killed["params.algo.name"]) == ("KILLED", "killed", "ddpn")
    assert not [c for c in runs.columns if c.startswith("tags.mlflow.")]
    with gzip.open(written["out"] / archive_read.METRICS, "rb") as f:   # mtime 0: the same runs, the same bytes
        f.read()
    assert (written["out"] / archive_read.METRICS).read_bytes()[4:8] == b"\0\0\0\0"
    metrics = pd.read_csv(written["out"] / archive_read.METRICS)
    rid = killed["run_id"]
    assert metrics[metrics.run_id == rid][["key", "step", "value"]].values.tolist() == [["train/avg_reward", 150, 50.0]]


def test_import_rebuilds_the_same_report(written, imported):  # noqa: F811
    a = pd.read_csv(written["out"] / "summary.csv")
    b = pd.read_csv(imported["out"] / "summary.csv")
    assert list(a.columns) == list(b.columns) and len(a) == len(b)
    for col in a.columns:   # seeds are summed in run-id order: a mean may differ in its last bit
        if a[col].dtype.kind == "f":
            assert np.allclose(a[col], b[col], rtol=1e-14, atol=0, equal_nan=True), col
        else:
            assert a[col].fillna("").tolist() == b[col].fillna("").tolist(), col
    again = pd.read_csv(imported["out"] / archive_read.RUNS, dtype=str, keep_default_na=False)
    first = pd.read_csv(written["out"] / archive_read.RUNS, dtype=str, keep_default_na=False)
    assert len(again) == len(first)
    source = again.set_index("tags." + archive_read.SOURCE_TAG)
    for row in first.to_dict("records"):
        new = source.loc[row["run_id"]]
        for col in ("experiment", "run_name", "mlflow_status", "start_time", "end_time"):
            assert new[col] == row[col], (col, row["run_id"])
        for col in (c for c in first.columns if c.startswith(("params.", "tags."))):
            assert new[col] == row[col], (col, row["run_id"])
    a = pd.read_csv(written["out"] / archive_read.METRICS).drop(columns="run_id")
    b = pd.read_csv(imported["out"] / archive_read.METRICS)
    b["run_id"] = b["run_id"].map(dict(zip(again["run_id"], again["tags." + archive_read.SOURCE_TAG])))
    b = b.sort_values(["run_id", "key", "step", "timestamp"], kind="stable").drop(columns="run_id")
    a_sorted = pd.read_csv(written["out"] / archive_read.METRICS).sort_values(["run_id", "key", "step", "timestamp"],
                                                                       kind="stable").drop(columns="run_id")
    assert len(a) == len(b)
    assert a_sorted.values.tolist() == b.values.tolist()                   # exact floats, steps, timestamps


def test_import_twice_adds_nothing_and_the_running_run_stays_running(written, imported):  # noqa: F811
    before = run_count(imported["db"])
    n = len(pd.read_csv(written["out"] / archive_read.RUNS))
    assert before == n + 1                  # and the report run of the rebuilt report
    assert archive.import_dirs(imported["uri"], [written["out"]]) == [(written["out"], 0, 0, n)]
    assert run_count(imported["db"]) == before
    client = MlflowClient(imported["uri"])
    exp = client.get_experiment_by_name("synth").experiment_id
    statuses = sorted(r.info.status for r in client.search_runs([exp]))
    assert statuses.count("RUNNING") == 1 and statuses.count("KILLED") == 1 and statuses.count("FAILED") == 3


def test_import_into_the_store_it_came_from_adds_nothing(written, store):  # noqa: F811
    n = len(pd.read_csv(written["out"] / archive_read.RUNS))
    assert archive.import_dirs(store["uri"], [written["out"]]) == [(written["out"], 0, 0, n)]


@pytest.mark.parametrize("case, expected", [
    ("no_folder", "dpnlab: error: import: no folder "),
    ("no_runs_csv", "dpnlab: error: import: no runs.csv in "),
    ("bad_key", "dpnlab: error: import: unknown key 'report.out'"),
    ("nothing", "dpnlab: error: import: no folder given"),
    ("no_column", "dpnlab: error: import: "),
    ("stray_metrics", "dpnlab: error: import: "),
])
def test_bad_import_input_is_one_line_exit_2_and_no_store(case, expected, written, tmp_path, capsys):  # noqa: F811
    db = tmp_path / "new.db"
    folder = tmp_path / "arch"
    folder.mkdir()
    args = [str(folder), f"tracking.uri=sqlite:///{db}"]
    if case == "no_folder":
        args[0] = str(tmp_path / "missing")
    elif case == "bad_key":
        args.append("report.out=x")
    elif case == "nothing":
        args = [f"tracking.uri=sqlite:///{db}"]
    elif case in ("no_column", "stray_metrics"):
        runs = pd.read_csv(written["out"] / archive_read.RUNS, dtype=str, keep_default_na=False)
        metrics = pd.read_csv(written["out"] / archive_read.METRICS)
        if case == "no_column":
            runs = runs.drop(columns="mlflow_status")
            expected += f"{folder / archive_read.RUNS} lacks the column(s) mlflow_status"
        else:
            runs = runs.iloc[1:]
            expected += f"{folder / archive_read.METRICS} line "
        runs.to_csv(folder / archive_read.RUNS, index=False)
        metrics.to_csv(folder / archive_read.METRICS, index=False)
    good = tmp_path / "good"             # a good folder first: nothing of it may be imported either
    good.mkdir()
    for name in (archive_read.RUNS, archive_read.METRICS):
        (good / name).write_bytes((written["out"] / name).read_bytes())
    assert import_runs.main(args if case == "nothing" else [str(good), *args]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith(expected), lines
    assert not db.exists()


def test_dpnlab_import_on_the_command_line(written, tmp_path):  # noqa: F811
    db = tmp_path / "cli.db"
    p = run_cli(["import", written["out"], f"tracking.uri=sqlite:///{db}"], tmp_path)
    assert p.returncode == 0, p.stderr
    n = len(pd.read_csv(written["out"] / archive_read.RUNS))
    assert run_count(db) == n and f" {n} " in p.stdout
    p = run_cli(["import", tmp_path / "nope"], tmp_path)
    assert p.returncode == 2 and error_lines(p.stderr) == [f"dpnlab: error: import: no folder {tmp_path / 'nope'}"]
