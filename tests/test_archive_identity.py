"""``dpnlab import`` keeps each run once, as its best copy, whatever the order of the folders.

A run is its original id across export/import rounds (``dpnlab.source_run``); of several copies
the FINISHED one beats a RUNNING snapshot, then more metric rows, later end, content digest. So
two archives imported in either order give the same store and the same claims, a folder
imported twice or re-archived adds nothing, a damaged archive is refused whole (one line naming
file and line, exit 2, the store as it was), and no archive carries a path of the machine.
The archives are written by hand here, a few runs each: seconds per test.
"""

from __future__ import annotations

import gzip
import shutil
import sqlite3

import pandas as pd
import pytest
from conftest import error_lines
from mlflow.entities import ViewType
from mlflow.tracking import MlflowClient

from dpnlab.commands import claims as claims_cmd
from dpnlab.commands import import_runs, report
from dpnlab.config import ReportConfig
from dpnlab.store import archive, archive_read

T0 = 1_797_000_000_000          # ms
STEPS = (150, 300, 450)


def _row(run_id: str, algo: str, seed: int, train: list[float], status: str = "FINISHED", end: int | None = 0,
         tags: dict | None = None, source: str = "", start: int | None = None) -> tuple[dict, list[tuple]]:
    """One archived run of experiment fig5 (reacher 5-DOF) and its metric rows."""
    start = T0 + 1000 * seed + (100 if algo == "dqn" else 0) if start is None else start
    row = {"run_id": run_id, "experiment": "fig5", "run_name": f"{algo}-eta1-s{seed}", "mlflow_status": status,
           "start_time": str(start), "end_time": "" if end is None else str(start + 60_000 + end),
           "params.algo.name": algo, "params.task.name": "reacher", "params.task.n_dof": "5",
           "params.init.name": "none", "params.eta": "1.0", "params.seed": str(seed),
           "tags.algo": algo, "tags.task": "reacher", "tags.init": "none",
           "tags.status": {"FINISHED": "finished", "RUNNING": "running"}.get(status, "failed"),
           "tags.dpnlab.source_run": source}
    row |= {f"tags.{k}": v for k, v in (tags or {}).items()}
    metrics = [(run_id, "train/avg_reward", s, v, start + s) for s, v in zip(STEPS, train)]
    return row, metrics


def _write(folder, runs: list[tuple[dict, list[tuple]]]):
    """runs.csv and metrics.csv.gz as dpnlab report writes them."""
    folder.mkdir(parents=True, exist_ok=True)
    table = pd.DataFrame([r for r, _ in runs]).fillna("")
    table.to_csv(folder / archive_read.RUNS, index=False)
    metrics = pd.DataFrame([m for _, ms in runs for m in ms], columns=list(archive_read.METRIC_COLUMNS))
    metrics.to_csv(folder / archive_read.METRICS, index=False, compression={"method": "gzip", "mtime": 0})
    return folder


# ddpn seeds 0, 1 and dqn seeds 0, 1 finished; a diverged dqn seed 2. X = ddpn seed 1.
DDPN0 = _row("a0" * 16, "ddpn", 0, [-1.0, -0.6, -0.3])
X_RUNNING = _row("b1" * 16, "ddpn", 1, [-1.0, -0.5], status="RUNNING", end=None)
X_FINISHED = _row("b1" * 16, "ddpn", 1, [-1.0, -0.5, -0.29], end=500)
DQN0 = _row("c0" * 16, "dqn", 0, [-1.0, -0.9, -0.8])
DQN1 = _row("c1" * 16, "dqn", 1, [-1.0, -0.9, -0.79])
DIVERGED = _row("d2" * 16, "dqn", 2, [-1.0, 1e7], status="FAILED", tags={"status": "diverged", "diverged": "loss nan"})


def _again(copy: tuple[dict, list[tuple]], new_id: str) -> tuple[dict, list[tuple]]:
    """``copy`` as a store that imported it archives it again: a new run id, the original as tag."""
    row, metrics = copy
    return row | {"run_id": new_id, "tags.dpnlab.source_run": row["run_id"]}, [(new_id, *m[1:]) for m in metrics]


@pytest.fixture
def folders(tmp_path) -> dict:
    """A: X still RUNNING; B: X FINISHED, the diverged run and DDPN0 as re-archived copies."""
    return {"A": _write(tmp_path / "A", [DDPN0, X_RUNNING, DQN0, DQN1, DIVERGED]),
            "B": _write(tmp_path / "B", [X_FINISHED, _again(DIVERGED, "e2" * 16), _again(DDPN0, "e0" * 16)])}


def content(uri: str) -> dict:
    """identity -> every active copy: experiment, name, status, times, params, tags, histories."""
    client = MlflowClient(uri)
    exps = {e.experiment_id: e.name for e in client.search_experiments()}
    held: dict = {}
    for r in client.search_runs(list(exps), "", run_view_type=ViewType.ACTIVE_ONLY):
        tags = {k: v for k, v in r.data.tags.items() if not k.startswith("mlflow.")}
        hist = sorted((k, m.step, m.timestamp, repr(m.value)) for k in r.data.metrics
                      for m in client.get_metric_history(r.info.run_id, k))
        held.setdefault(tags.get(archive_read.SOURCE_TAG, r.info.run_id), []).append(
            (exps[r.info.experiment_id], r.info.run_name, r.info.status, r.info.start_time, r.info.end_time,
             sorted(r.data.params.items()), sorted(tags.items()), hist))
    return held


def _claims(uri: str, out, monkeypatch) -> str:
    monkeypatch.chdir(out.parent)
    assert claims_cmd.main([f"tracking.uri={uri}", f"report.out={out}"]) == 0
    return (out / "claims.csv").read_text()


def test_two_archives_in_either_order_give_one_store_and_the_same_claims(folders, tmp_path, monkeypatch):
    one, two = f"sqlite:///{tmp_path / 'ab.db'}", f"sqlite:///{tmp_path / 'ba.db'}"
    assert archive.import_dirs(one, [folders["A"]]) == [(folders["A"], 5, 0, 0)]
    assert archive.import_dirs(one, [folders["B"]]) == [(folders["B"], 1, 1, 2)]   # X replaced, 2 already there
    assert archive.import_dirs(two, [folders["B"], folders["A"]]) == [(folders["B"], 3, 0, 0),
                                                                      (folders["A"], 2, 0, 3)]
    held = content(one)
    assert held == content(two)
    assert sorted(held) == sorted(r["run_id"] for r, _ in (DDPN0, X_FINISHED, DQN0, DQN1, DIVERGED))
    assert all(len(copies) == 1 for copies in held.values())       # the re-archived copies are no new runs
    x = held[X_FINISHED[0]["run_id"]][0]
    assert (x[2], x[4], [h[3] for h in x[7]]) == ("FINISHED", T0 + 1000 + 60_500, ["-1.0", "-0.5", "-0.29"])
    d = held[DIVERGED[0]["run_id"]][0]
    assert d[2] == "FAILED" and ("diverged", "loss nan") in d[6] and ("status", "diverged") in d[6]
    a = _claims(one, tmp_path / "claims_ab", monkeypatch)
    assert a == _claims(two, tmp_path / "claims_ba", monkeypatch)
    verdicts = pd.read_csv(tmp_path / "claims_ab" / "claims.csv", keep_default_na=False)
    assert "fig5" in set(verdicts.loc[verdicts["claim"] == "fig5_dpn_above_dqn", "experiment"])   # judged on them


def test_the_deleted_copy_is_no_run_of_the_report(folders, tmp_path):
    uri = f"sqlite:///{tmp_path / 's.db'}"
    archive.import_dirs(uri, [folders["A"]])
    archive.import_dirs(uri, [folders["B"]])
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("fig5").experiment_id
    every = client.search_runs([exp], "", run_view_type=ViewType.ALL)
    assert len(every) == 6 and sum(r.info.lifecycle_stage == "deleted" for r in every) == 1
    selected = report.select(client, report.Options(report=ReportConfig(experiment=["fig5"])))
    assert len(selected) == 5 and "RUNNING" not in {r.info.status for r in selected}


@pytest.mark.parametrize("order", ["running first", "finished first"])
def test_the_finished_copy_wins_in_either_order(order, tmp_path):
    running, finished = _write(tmp_path / "r", [X_RUNNING]), _write(tmp_path / "f", [X_FINISHED])
    uri = f"sqlite:///{tmp_path / 's.db'}"
    for folder in ([running, finished] if order == "running first" else [finished, running]):
        archive.import_dirs(uri, [folder])
    (copy,) = content(uri)[X_FINISHED[0]["run_id"]]
    assert copy[2] == "FINISHED" and len(copy[7]) == 3


@pytest.mark.parametrize("status, end", [("RUNNING", None), ("RUNNING", 300), ("KILLED", None), ("FAILED", 900)])
def test_status_and_times_come_through_as_archived(status, end, tmp_path):
    """MLflow puts *now* into a missing time; a run RUNNING again after a resume keeps its last end."""
    row = _row("ab" * 16, "dqn", 3, [-1.0], status=status, end=end)
    uri = f"sqlite:///{tmp_path / 's.db'}"
    folder = _write(tmp_path / "a", [row])
    archive.import_dirs(uri, [folder])
    (copy,) = content(uri)[row[0]["run_id"]]
    assert (copy[2], copy[3], copy[4]) == (status, int(row[0]["start_time"]), None if end is None else
                                           int(row[0]["end_time"]))
    assert archive.import_dirs(uri, [folder]) == [(folder, 0, 0, 1)]


def test_an_archive_imported_twice_adds_nothing(folders, tmp_path):
    uri = f"sqlite:///{tmp_path / 's.db'}"
    archive.import_dirs(uri, [folders["A"], folders["B"]])
    before = content(uri)
    assert archive.import_dirs(uri, [folders["B"], folders["A"], folders["A"]]) == [
        (folders["B"], 0, 0, 3), (folders["A"], 0, 0, 5), (folders["A"], 0, 0, 5)]
    assert content(uri) == before


def test_a_folder_archived_from_imported_runs_adds_no_copy(folders, tmp_path, monkeypatch):
    first = f"sqlite:///{tmp_path / 'first.db'}"
    archive.import_dirs(first, [folders["A"]])
    client = MlflowClient(first)
    runs, _ = report.load(client, report.select(client, report.Options(report=ReportConfig())))
    again = tmp_path / "again"
    again.mkdir()
    archive.write(again, client, runs)                          # what dpnlab report writes over imported runs
    table = pd.read_csv(again / archive_read.RUNS, dtype=str, keep_default_na=False)
    assert sorted(table["tags.dpnlab.source_run"]) == sorted(r["run_id"] for r, _ in (DDPN0, X_RUNNING, DQN0, DQN1,
                                                                                      DIVERGED))
    assert archive.import_dirs(first, [again]) == [(again, 0, 0, 5)]
    fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
    archive.import_dirs(fresh, [again, folders["A"]])
    assert content(fresh) == content(first)


def test_a_copy_tagged_by_an_older_import_is_one_run_with_its_original(tmp_path):
    """An older ``dpnlab import`` tagged a re-archived run with the id it had in the store that
    archived it; the row of that archive names both ids, so the copies merge."""
    uri = f"sqlite:///{tmp_path / 's.db'}"
    rearchived = _again(DQN0, "f0" * 16)
    archive.import_dirs(uri, [_write(tmp_path / "one", [DQN0])])
    client = MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("fig5").experiment_id])
    client.set_tag(run.info.run_id, archive_read.SOURCE_TAG, rearchived[0]["run_id"])   # as the older import did
    assert archive.import_dirs(uri, [_write(tmp_path / "two", [rearchived])]) == [(tmp_path / "two", 0, 0, 1)]
    assert list(content(uri)) == [DQN0[0]["run_id"]]


def test_the_order_of_copies_is_total():
    def copy(status, n, end, name="x"):
        metrics = [("k", s, s, 0.5) for s in range(n)]
        info = {"experiment": "e", "name": name, "status": status, "start": 1, "end": end}
        return archive_read.canonical_copy("id", info, {}, {}, metrics, "id")
    ranked = [copy("RUNNING", 1, None), copy("SCHEDULED", 2, None), copy("KILLED", 1, 5), copy("FAILED", 1, 9),
              copy("FAILED", 3, 2), copy("FINISHED", 1, 1), copy("FINISHED", 2, 1), copy("FINISHED", 2, 3)]
    assert sorted(reversed(ranked), key=archive_read.Copy.order) == ranked
    a, b = copy("FINISHED", 2, 3, "a"), copy("FINISHED", 2, 3, "b")
    assert a.order() != b.order() and (a.order() > b.order()) == (a.digest > b.digest)
    assert copy("FINISHED", 2, 3).order() == copy("FINISHED", 2, 3).order()


# ---------------------------------------------------------------------------------- damaged archives
def _damage(folder, case: str) -> str:
    """Damage one file of ``folder``; the error expected after ``dpnlab: error: import: <file> ``."""
    runs, metrics = folder / archive_read.RUNS, folder / archive_read.METRICS
    text = runs.read_text()
    lines = text.splitlines(keepends=True)
    rows = [m.decode() for m in gzip.decompress(metrics.read_bytes()).splitlines(keepends=True)]
    set_gz = lambda body: metrics.write_bytes(gzip.compress("".join(body).encode()))
    n = len(lines[0].split(","))
    if case == "cut":
        runs.write_text(text[:-25])
        return f"{runs} line 6: the file ends inside this row (cut short: no final newline)"
    if case == "short_row":
        runs.write_text(text[:-25] + "\n")
        return f"{runs} line 6: {len(lines[5][:-25].split(','))} fields, the header has {n} (a row cut short?)"
    if case == "status":
        runs.write_text(text.replace(",FAILED,", ",DONE,"))
        return (f"{runs} line 6: mlflow_status 'DONE' is not an MLflow status "
                "(FAILED, FINISHED, KILLED, RUNNING, SCHEDULED)")
    if case == "no_column":
        pd.read_csv(runs, dtype=str, keep_default_na=False).drop(columns="experiment").to_csv(runs, index=False)
        return f"{runs} lacks the column(s) experiment"
    if case == "start_time":
        runs.write_text(text.replace(f",{T0},", ",yesterday,"))
        return f"{runs} line 2: start_time 'yesterday' is not a time in ms"
    if case == "empty_run_id":
        runs.write_text(text.replace("c1" * 16, ""))
        return f"{runs} line 5: run_id is empty"
    if case == "run_id_twice":
        runs.write_text(text + lines[1])
        return f"{runs} line 7: run_id {'a0' * 16} again (line 2)"
    if case == "step":
        set_gz(rows[:5] + [rows[5].replace(",300,", ",3e2x,")] + rows[6:])
        return f"{metrics} line 6: step '3e2x' is not an integer"
    if case == "value":
        set_gz(rows[:2] + [rows[2].replace(",-0.6,", ",high,")] + rows[3:])
        return f"{metrics} line 3: value 'high' is not a number"
    if case == "metric_row_cut":
        set_gz(rows + [rows[-1].rsplit(",", 1)[0] + "\n"])
        return f"{metrics} line {len(rows) + 1}: timestamp '' is not an integer (a row cut short?)"
    if case == "metric_extra_field":
        set_gz(rows[:2] + [rows[2].rstrip("\n") + ",7\n"] + rows[3:])
        return f"{metrics} line 3: 6 fields, the header has 5"
    if case == "stray_run":
        set_gz(rows + ["99" * 16 + ",train/avg_reward,150,-1.0,1\n"])
        return f"{metrics} line {len(rows) + 1}: run_id '{'99' * 16}' is not a run_id of runs.csv"
    if case == "not_gzip":
        metrics.write_text("".join(rows))
        return f"{metrics} is not a gzip-compressed CSV file (Not a gzipped file (b'ru'))"
    if case == "gzip_cut":
        metrics.write_bytes(metrics.read_bytes()[:-9])
        return f"{metrics} is not a gzip-compressed CSV file (Compressed file ended before the end-of-stream marker "
    raise AssertionError(case)


CASES = ["cut", "short_row", "status", "no_column", "start_time", "empty_run_id", "run_id_twice", "step", "value",
         "metric_row_cut", "metric_extra_field", "stray_run", "not_gzip", "gzip_cut"]


@pytest.mark.parametrize("case", CASES)
def test_a_damaged_archive_is_one_line_exit_2_and_the_store_as_it_was(case, folders, tmp_path, capsys):
    bad = shutil.copytree(folders["A"], tmp_path / "bad")
    expected = _damage(bad, case)
    db = tmp_path / "store.db"
    archive.import_dirs(f"sqlite:///{db}", [_write(tmp_path / "dqn", [DQN0])])
    before, size = content(f"sqlite:///{db}"), db.stat().st_size
    fresh = tmp_path / "fresh.db"
    for target in (db, fresh):       # a good folder first: nothing of it is imported either
        assert import_runs.main([str(folders["B"]), str(bad), f"tracking.uri=sqlite:///{target}"]) == 2
        lines = error_lines(capsys.readouterr().err)
        assert len(lines) == 1 and lines[0].startswith(f"dpnlab: error: import: {expected}"), lines
    assert content(f"sqlite:///{db}") == before and db.stat().st_size == size
    assert not fresh.exists() and not list(tmp_path.glob("fresh.db*"))


@pytest.mark.parametrize("case", ["text", "other_sqlite"])
def test_a_store_that_is_no_mlflow_store_is_one_line_and_left_alone(case, folders, tmp_path, capsys):
    db = tmp_path / "x.db"
    if case == "text":
        db.write_text("not a database, just notes\n" * 10)
        expected = f"dpnlab: error: tracking.uri: {db} is not a sqlite database (file is not a database)"
    else:
        con = sqlite3.connect(db)
        con.execute("create table notes (t text)")
        con.commit()
        con.close()
        expected = f"dpnlab: error: tracking.uri: {db} is a sqlite database but not an MLflow store (no runs table)"
    data = db.read_bytes()
    assert import_runs.main([str(folders["A"]), f"tracking.uri=sqlite:///{db}"]) == 2
    assert error_lines(capsys.readouterr().err) == [expected]
    assert db.read_bytes() == data


# ---------------------------------------------------------------------------------- machine paths
@pytest.mark.parametrize("text, portable", [
    ("sqlite:////home/ann/exp/runs/mlflow.db", "sqlite:///runs/mlflow.db"),
    ("/home/ann/exp/runs/sweeps/day/time/0-dpn", "runs/sweeps/day/time/0-dpn"),
    ("/data/demos/reacher-L300.npz", "<abs>/reacher-L300.npz"),
    ("file:///scratch/artifacts", "<abs>/artifacts"),
    ("algo=dpn resume=/tmp/x/runs/s/ck.pt tracking.uri=/srv/m.db threads=1",
     "algo=dpn resume=runs/s/ck.pt tracking.uri=<abs>/m.db threads=1"),
    ("dpnlab/Reacher-v0", "dpnlab/Reacher-v0"),
    ("5/15/25/50 DOF, U = 80 / 3, see https://example.org/a/b", "5/15/25/50 DOF, U = 80 / 3, see https://example.org/a/b"),
    ("runs/sweeps/a", "runs/sweeps/a"),
    ("<abs>/m.db", "<abs>/m.db"),
])
def test_portable_paths(text, portable):
    assert archive_read.portable(text) == portable
    assert archive_read.portable(portable) == portable                  # archives written before read alike


def test_an_archive_carries_no_path_of_the_machine(tmp_path):
    home = tmp_path / "machine" / "exp"
    uri = f"sqlite:///{tmp_path / 'src.db'}"
    client = MlflowClient(uri)
    exp = client.create_experiment("fig5", artifact_location=(tmp_path / "art").as_uri())
    run = client.create_run(exp, run_name="ddpn-eta1-s0", tags={
        "out_dir": str(home / "runs/sweeps/d/t/0-ddpn/seed0"), "sweep_dir": str(home / "runs/sweeps/d/t"),
        "demo_source": str(tmp_path / "elsewhere/demo.npz"), "overrides": f"algo=ddpn resume={home}/runs/c.pt"})
    for key, value in {"tracking.uri": f"sqlite:///{home}/runs/mlflow.db", "tracking.artifacts": str(home / "art"),
                       "algo.name": "ddpn", "seed": "0"}.items():
        client.log_param(run.info.run_id, key, value)
    client.log_metric(run.info.run_id, "train/avg_reward", -0.5, step=150)
    client.set_terminated(run.info.run_id)
    runs, _ = report.load(client, client.search_runs([exp]))
    out = tmp_path / "out"
    out.mkdir()
    archive.write(out, client, runs)
    text = (out / archive_read.RUNS).read_text()
    assert str(tmp_path) not in text and "/machine" not in text
    row = pd.read_csv(out / archive_read.RUNS, dtype=str, keep_default_na=False).iloc[0]
    assert (row["params.tracking.uri"], row["params.tracking.artifacts"]) == ("sqlite:///runs/mlflow.db", "<abs>/art")
    assert (row["tags.out_dir"], row["tags.sweep_dir"]) == ("runs/sweeps/d/t/0-ddpn/seed0", "runs/sweeps/d/t")
    assert (row["tags.demo_source"], row["tags.overrides"]) == ("<abs>/demo.npz", "algo=ddpn resume=runs/c.pt")
    assert (row["start_time"], row["end_time"]) == (str(run.info.start_time), str(client.get_run(
        run.info.run_id).info.end_time))                        # integer ms, no '.0'
    # an archive written before, paths and all, is the same run as this one: importing both adds one
    old = tmp_path / "old"
    old.mkdir()
    runs.drop(columns=[c for c in runs.columns if c not in archive_read.RUN_COLUMNS and not c.startswith(
        ("params.", "tags."))]).to_csv(old / archive_read.RUNS, index=False)
    shutil.copy(out / archive_read.METRICS, old / archive_read.METRICS)
    assert "/machine" in (old / archive_read.RUNS).read_text()
    target = f"sqlite:///{tmp_path / 'new.db'}"
    assert archive.import_dirs(target, [old, out]) == [(old, 1, 0, 0), (out, 0, 0, 1)]
    (copy,) = content(target)[run.info.run_id]
    assert ("out_dir", "runs/sweeps/d/t/0-ddpn/seed0") in copy[6]
