"""A fresh sqlite store starts as a copy of a cached, migrated schema (dpnlab.store.sqlite_store.schema_template).

MLflow's own creation runs ~60 alembic migrations (5-12 s on 2 cores) for every new store; the
copy must be the store MLflow would have made — same schema, same migration head, the Default
experiment placed by the working directory and the time of creation — and the cache may never be
a reason for a store not to open.
"""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest

from dpnlab.store import tracking


def _open_in(folder: Path, monkeypatch, cache: str) -> Path:
    folder.mkdir(parents=True)
    monkeypatch.chdir(folder)
    monkeypatch.setenv("DPNLAB_CACHE_DIR", cache)
    db = folder / "runs" / "mlflow.db"
    client = tracking.open_store(f"sqlite:///{db}")
    client.get_experiment("0")          # the store answers
    return db


def _read(db: Path) -> dict:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        tables = [n for (n,) in con.execute("select name from sqlite_master where type='table' order by name")]
        # MLflow's own migrations order a table's constraints and indexes differently run to run
        # (two stores it made itself differ so): compare each object's SQL as a sorted set of lines
        objects = con.execute("select type, name, tbl_name, sql from sqlite_master order by type, name")
        return {"schema": [(kind, name, table, sorted(ln.strip().rstrip(", ") for ln in (sql or "").splitlines()))
                           for kind, name, table, sql in objects],
                "rows": {t: con.execute(f'select count(*) from "{t}"').fetchone()[0] for t in tables},
                "head": con.execute("select version_num from alembic_version").fetchall(),
                "workspaces": con.execute("select * from workspaces").fetchall(),
                "default": con.execute("select experiment_id, name, artifact_location, lifecycle_stage, creation_time,"
                                       " last_update_time, workspace from experiments").fetchall()}
    finally:
        con.close()


def test_a_store_from_the_template_is_the_store_mlflow_makes(tmp_path, monkeypatch):
    mlflow_made = _read(_open_in(tmp_path / "a", monkeypatch, "off"))
    assert not any(tmp_path.glob("cache*"))
    t0 = int(time.time() * 1000)
    copied = _read(_open_in(tmp_path / "b", monkeypatch, str(tmp_path / "cache")))
    t1 = int(time.time() * 1000)
    templates = list((tmp_path / "cache").glob("mlflow-*-schema.db"))
    assert len(templates) == 1 and not list((tmp_path / "cache").glob(".build-*"))
    assert _read(templates[0])["rows"]["experiments"] == 0        # no Default experiment in the template
    for key in ("schema", "rows", "head", "workspaces"):
        assert copied[key] == mlflow_made[key], key
    assert copied["rows"]["experiments"] == 1 and copied["rows"]["runs"] == 0
    (exp_id, name, location, stage, created, updated, ws), = copied["default"]
    (ref_id, ref_name, ref_location, ref_stage, _, _, ref_ws), = mlflow_made["default"]
    assert (exp_id, name, stage, ws) == (ref_id, ref_name, ref_stage, ref_ws)
    assert location == ref_location.replace(str(tmp_path / "a"), str(tmp_path / "b"))
    assert location == str(tmp_path / "b" / "mlruns" / "0")      # where MLflow puts it: by the cwd, now
    assert t0 <= created == updated <= t1
    # a second store copies the same template (nothing rebuilt)
    stamp = templates[0].stat().st_mtime_ns
    _open_in(tmp_path / "c", monkeypatch, str(tmp_path / "cache"))
    assert templates[0].stat().st_mtime_ns == stamp


def test_a_store_that_exists_is_never_replaced(tmp_path, monkeypatch):
    db = _open_in(tmp_path / "a", monkeypatch, str(tmp_path / "cache"))
    client = tracking.open_store(f"sqlite:///{db}")
    client.create_experiment("kept")
    again = tracking.open_store(f"sqlite:///{db}")
    assert again.get_experiment_by_name("kept") is not None


@pytest.mark.parametrize("spoil", ["cache is a file", "template is garbage"])
def test_an_unusable_cache_still_opens_the_store(tmp_path, monkeypatch, spoil):
    import mlflow
    cache = tmp_path / "cache"
    if spoil == "cache is a file":
        cache.write_text("not a folder")
    else:
        cache.mkdir()
        (cache / f"mlflow-{mlflow.__version__}-schema.db").write_bytes(b"this is not sqlite" * 100)
    db = _open_in(tmp_path / "a", monkeypatch, str(cache))
    got = _read(db)
    assert got["rows"]["experiments"] == 1 and got["head"]
    assert not list((tmp_path / "a" / "runs").glob(".*.part"))    # no half-copied file left beside it
