"""Hostile and careless input: a store that moved, is read-only or is no store; an empty
``resume=``; an OpenGL backend that cannot render; a checkpoint of another network; a poisoned
store template; a loss threshold of inf; Hydra's own keys given wrong.

Each is one line (``dpnlab: error: ...``, exit 2 for input), and nothing is created: no store,
no Hydra dir, no MLflow run. Runs are trained in-process (seconds); each test works in its own
temporary directory.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
import subprocess
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
from conftest import error_lines, run_cli, run_count
from mlflow.tracking import MlflowClient
from test_cli import assert_input_error, run_inproc

SMOKE = ["experiment=smoke", "threads=1"]


def _train(cwd: Path, *extra: str) -> SimpleNamespace:
    """A finished smoke run in ``cwd`` (in-process, as the command does: an absolute store URI)."""
    from dpnlab.commands.train import train
    from dpnlab.config import compose
    from dpnlab.store.tracking import resolve_uri
    here = os.getcwd()
    os.chdir(cwd)
    try:
        cfg = compose([*SMOKE, "iterations=1", *extra])
        cfg.tracking.uri = resolve_uri(cfg.tracking.uri)
        summary = train(cfg, out_dir=cwd / "runs" / "r")
    finally:
        os.chdir(here)
    return SimpleNamespace(cwd=cwd, run_dir=cwd / "runs" / "r", run_id=summary["run_id"],
                           db=Path(cfg.tracking.uri.removeprefix("sqlite:///")))


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> SimpleNamespace:
    return _train(tmp_path_factory.mktemp("finished"))


def one_line(res, *needles: str) -> str:
    """exit 2 and one ``dpnlab: error:`` line holding every needle."""
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1, (res.returncode, res.stderr[-3000:])
    assert lines[0].startswith("dpnlab: error: ") and all(n in lines[0] for n in needles), (needles, lines[0])
    return lines[0]


def hydra_dirs(cwd: Path) -> list[Path]:
    return [p for p in (cwd / "runs" / "hydra").glob("*/*")] if (cwd / "runs" / "hydra").is_dir() else []


# ------------------------------------------------------------------------------ 4. a store that moved
def test_resume_whose_store_moved_is_one_line_and_makes_no_store(tmp_path, capsys):
    """Seen: a traceback ("Run with id=… not found"), a new empty store where the old one was,
    and a stray Hydra dir."""
    done = _train(tmp_path)
    moved = tmp_path / "moved.db"
    done.db.rename(moved)
    res = run_inproc(["train", f"resume={done.run_dir}", "iterations=2"], tmp_path, capsys)
    one_line(res, "resume", f"sqlite:///{done.db}", "does not exist")
    assert not done.db.exists() and hydra_dirs(tmp_path) == []


def test_resume_whose_recorded_store_elsewhere_is_gone_creates_nothing_there(tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    work = tmp_path / "work"
    work.mkdir()
    done = _train(work, f"tracking.uri=sqlite:///{elsewhere / 'store.db'}")
    shutil.rmtree(elsewhere)
    res = run_inproc(["train", f"resume={done.run_dir}"], work, capsys)
    one_line(res, "resume", "does not exist")
    assert not elsewhere.exists() and hydra_dirs(work) == []


def test_resume_into_a_store_that_lacks_the_run_is_one_line(tmp_path):
    """A process of its own: this one's MLflow keeps the replaced file open."""
    done = _train(tmp_path)
    done.db.unlink()
    (tmp_path / "other").mkdir()
    shutil.copyfile(_train(tmp_path / "other").db, done.db)      # another store at the same path
    res = run_cli(["train", f"resume={done.run_dir}", "iterations=2"], tmp_path)
    one_line(res, "resume", done.run_id, "is not in the store")
    assert hydra_dirs(tmp_path) == []


# ------------------------------------------------------------------------------ 5. an empty resume=
@pytest.mark.parametrize("value", ["", " "])
def test_an_empty_resume_is_an_error_not_a_fresh_run(tmp_path, capsys, value):
    res = run_inproc(["train", *SMOKE, f"resume={value}"], tmp_path, capsys)
    assert_input_error(res, tmp_path, "resume", "empty")
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------------------ 7. read-only and broken stores
@contextlib.contextmanager
def read_only(folder: Path) -> Iterator[None]:
    """``folder`` made read-only: a read-only bind mount as root (root writes through a chmod),
    a chmod otherwise."""
    if os.geteuid() == 0:
        ok = subprocess.run(["mount", "--bind", str(folder), str(folder)], capture_output=True).returncode == 0
        ok = ok and subprocess.run(["mount", "-o", "remount,bind,ro", str(folder)],
                                   capture_output=True).returncode == 0
        if not ok:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)
            pytest.skip("cannot bind-mount read-only here")
        try:
            yield
        finally:
            subprocess.run(["umount", "-l", str(folder)], check=False)
        return
    modes = {p: p.stat().st_mode for p in [folder, *folder.iterdir()]}
    for p in modes:
        p.chmod(0o555 if p.is_dir() else 0o444)
    try:
        yield
    finally:
        for p, mode in modes.items():
            p.chmod(mode)


@pytest.mark.parametrize("command", ["claims", "report"])
def test_reading_a_read_only_store_needs_no_lock(finished, tmp_path, capsys, command):
    """Seen: OSError [Errno 30] on the store's lock file: reading takes none now. ``report``
    writes its files and says, in one warning line, that it could not log them to the store."""
    store = tmp_path / "store"
    store.mkdir()
    shutil.copyfile(finished.db, store / "mlflow.db")
    before = (store / "mlflow.db").read_bytes()
    with read_only(store):
        res = run_inproc([command, f"tracking.uri=sqlite:///{store / 'mlflow.db'}",
                          f"report.out={tmp_path / 'out'}"], tmp_path, capsys)
    assert res.returncode == 0, res.stderr[-3000:]
    assert sorted(p.name for p in store.iterdir()) == ["mlflow.db"]        # no lock file, no journal
    assert (store / "mlflow.db").read_bytes() == before
    assert (tmp_path / "out" / ("claims.md" if command == "claims" else "summary.md")).is_file()
    assert "Traceback" not in res.stderr
    not_logged = [ln for ln in error_lines(res.stderr) if "not logged" in ln]
    head = f"dpnlab: warning: report not logged to the store: tracking.uri: cannot write the store {store}/mlflow.db"
    assert not_logged == [] if command == "claims" else (
        len(not_logged) == 1 and not_logged[0].startswith(head)
        and not_logged[0].endswith("a read-only store can be read, not written")), res.stderr[-3000:]


@pytest.mark.parametrize("command", ["report", "claims", "import", "train"])
def test_a_file_that_is_no_store_is_one_line(tmp_path, capsys, command):
    junk = tmp_path / "junk.db"
    junk.write_bytes(os.urandom(8192))
    uri = f"tracking.uri=sqlite:///{junk}"
    archives = sorted((Path(__file__).parents[1] / "docs" / "results").glob("*/runs.csv"))
    if command == "import" and not archives:
        pytest.skip("no archived runs in docs/results")
    args = {"report": ["report", uri], "claims": ["claims", uri], "train": ["train", *SMOKE, uri],
            "import": ["import", str(archives[0].parent) if archives else "", uri]}[command]
    res = run_inproc(args, tmp_path, capsys)
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1, res.stderr[-3000:]
    assert lines[0].startswith("dpnlab: error: tracking.uri: ") and str(junk) in lines[0], lines
    assert hydra_dirs(tmp_path) == []


# ------------------------------------------------------------------------------ 8. one line, not a traceback
@pytest.mark.parametrize("backend", ["bogus", "glfw"])
def test_an_opengl_backend_that_cannot_render_a_cloth_task_stops_before_the_run(tmp_path, backend):
    """Seen: MUJOCO_GL=bogus a raw traceback; =glfw (no display) the run made, then FAILED."""
    if backend == "glfw" and os.environ.get("DISPLAY"):
        pytest.skip("a display is there: glfw may render")
    res = run_cli(["train", "task=handkerchief", *SMOKE], tmp_path, env={"MUJOCO_GL": backend})
    line = assert_input_error(res, tmp_path, "MUJOCO_GL", repr(backend), "task=handkerchief")
    assert "egl or osmesa" in line and hydra_dirs(tmp_path) == []


def _other_network(state_path: Path, out: Path) -> Path:
    """The checkpoint with one weight of another shape (as a checkpoint of another network has)."""
    import torch
    state = torch.load(state_path, weights_only=True)

    def widen(tree) -> bool:
        for key, value in tree.items():
            if isinstance(value, dict) and widen(value):
                return True
            if isinstance(value, torch.Tensor) and value.ndim >= 2:
                tree[key] = torch.cat([value, value[:1]])
                return True
        return False

    assert widen(state["agent"])
    out.mkdir()
    torch.save(state, out / "checkpoint.pt")
    return out / "checkpoint.pt"


def test_rollout_of_a_checkpoint_whose_network_does_not_match_is_one_line(finished, tmp_path, capsys):
    ckpt = _other_network(finished.run_dir / "checkpoint.pt", tmp_path / "other")
    res = run_inproc(["rollout", f"run={ckpt}", f"tracking.uri=sqlite:///{finished.db}"], tmp_path, capsys)
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1, res.stderr[-3000:]
    assert lines[0].startswith(f"dpnlab: error: run: checkpoint {ckpt}: its network does not match its config"), lines
    assert sorted(p.name for p in ckpt.parent.iterdir()) == ["checkpoint.pt"]


def test_resume_of_a_checkpoint_whose_network_does_not_match_leaves_the_run_as_it_was(tmp_path, capsys):
    done = _train(tmp_path)
    ckpt = _other_network(done.run_dir / "checkpoint.pt", tmp_path / "other")
    os.replace(ckpt, done.run_dir / "checkpoint.pt")
    res = run_inproc(["train", f"resume={done.run_dir}", "iterations=2"], tmp_path, capsys)
    one_line(res, f"checkpoint {done.run_dir / 'checkpoint.pt'}: its network or memory does not match")
    run = MlflowClient(f"sqlite:///{done.db}").get_run(done.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["dpnlab.iterations"] == "1"


def test_rollout_into_a_read_only_folder_is_one_line(finished, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    with read_only(out):
        res = run_inproc(["rollout", f"run={finished.run_dir}", f"out={out}"], tmp_path, capsys)
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1, res.stderr[-3000:]
    assert lines[0].startswith(f"dpnlab: error: out: cannot write to {out} ("), lines
    assert list(out.iterdir()) == []


def _fake_template(cache: Path) -> Path:
    """What the old check took for a store template: intact sqlite, one alembic head, no experiment."""
    import mlflow
    cache.mkdir(parents=True, exist_ok=True)
    template = cache / f"mlflow-{mlflow.__version__}-schema.db"
    con = sqlite3.connect(template)
    with con:
        con.execute("create table alembic_version (version_num varchar(32) not null)")
        con.execute("insert into alembic_version values ('f4a9b2c7d1e6')")
        con.execute("create table experiments (experiment_id integer primary key, name text)")
    con.close()
    return template


@pytest.mark.parametrize("check", ["the template check", "the copy's open"])
def test_a_poisoned_store_template_never_poisons_a_store(tmp_path, monkeypatch, check):
    """Seen: such a template was copied into every new store, which MLflow could not use, and the
    copy stayed: the directory's store stayed broken with DPNLAB_CACHE_DIR=off too. Now the
    template is checked against this MLflow's head and tables; a copy MLflow cannot open is
    removed, with the template, and MLflow makes the store."""
    from dpnlab.store import sqlite_store, tracking
    _fake_template(tmp_path / "cache")
    monkeypatch.setenv("DPNLAB_CACHE_DIR", str(tmp_path / "cache"))
    if check == "the copy's open":            # a template that got past the check: the open catches it
        monkeypatch.setattr(sqlite_store, "_is_schema", lambda path: path.is_file())
    for k, cache in enumerate([str(tmp_path / "cache"), "off"]):
        monkeypatch.setenv("DPNLAB_CACHE_DIR", cache)
        work = tmp_path / f"w{k}"
        work.mkdir()
        monkeypatch.chdir(work)
        db = work / "runs" / "mlflow.db"
        client = tracking.open_store(f"sqlite:///{db}")
        exp = client.create_experiment("x")
        run = client.create_run(exp)
        client.log_metric(run.info.run_id, "m", 1.0)
        assert run_count(db) == 1
    monkeypatch.undo()
    assert not list((tmp_path / "w0" / "runs").glob(".*.part"))


# ------------------------------------------------------------------------------ 9. values and Hydra's keys
def test_an_infinite_loss_threshold_is_refused(tmp_path, capsys):
    res = run_inproc(["train", *SMOKE, "learn.loss_threshold=inf"], tmp_path, capsys)
    assert_input_error(res, tmp_path, "learn.loss_threshold", "finite")


def test_a_resume_that_extends_the_budget_records_it_as_a_tag(tmp_path, capsys):
    """MLflow params are immutable: params.iterations stays the budget the run started with, the
    tag dpnlab.iterations says the one it was last run to (docs/reliability.md)."""
    done = _train(tmp_path)
    res = run_inproc(["train", f"resume={done.run_dir}", "iterations=2"], tmp_path, capsys)
    assert res.returncode == 0, res.stderr[-3000:]
    run = MlflowClient(f"sqlite:///{done.db}").get_run(done.run_id)
    assert run.data.params["iterations"] == "1" and run.data.tags["dpnlab.iterations"] == "2"
    assert [m.step for m in MlflowClient(f"sqlite:///{done.db}").get_metric_history(done.run_id,
                                                                                    "train/avg_reward")] == [10, 20]


@pytest.mark.parametrize("override, needles", [
    ("hydra.run.dir=${bogus:1}", ["hydra.run.dir", "bogus"]),       # Hydra's error handler failed on it
    ("hydra/launcher=bogus", ["hydra/launcher/bogus", "joblib"]),
    ("hydra.job.chdir=maybe", ["hydra.job.chdir=maybe", "not a valid bool"]),
    ("hydra.foo=1", ["hydra.foo", "+hydra.foo=1"]),
    ("--cfg bogus", ["--cfg", "'bogus'", "'job'"]),                  # argparse's usage block before
    ("--bogus", ["unrecognized arguments: --bogus"]),
])
def test_hydras_own_keys_given_wrong_are_one_line(tmp_path, capsys, override, needles):
    res = run_inproc(["train", *SMOKE, *override.split()], tmp_path, capsys)
    assert_input_error(res, tmp_path, *needles)
    assert not (tmp_path / "runs").exists()


def test_overrides_after_an_option_of_hydra_are_taken(tmp_path, capsys):
    """``--cfg job`` then overrides (Hydra's parser took no override after an option dpnlab had
    put its own overrides before)."""
    res = run_inproc(["train", "--cfg", "job", *SMOKE, "eta=0.25", "-p", "eta"], tmp_path, capsys)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1] == "0.25"
