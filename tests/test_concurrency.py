"""Parallel writers on ONE embedded sqlite store.

Four processes open a *fresh* store at the same instant (with a fresh cache they race to build
the schema template of dpnlab.store.sqlite_store; with the cache off MLflow's schema creation and
alembic migrations race: "table alembic_version already exists", "duplicate column name"),
then each logs many metric batches at the same time. Every value must arrive and no
writer may fail on "database is locked".
"""

from __future__ import annotations

import multiprocessing as mp
import sqlite3
import time
from pathlib import Path

import pytest

from dpnlab.store import sqlite_store, tracking

WRITERS = 4
ITERATIONS = 200
KEYS = [f"m{k}" for k in range(8)]


def _writer(uri: str, art: str, idx: int, barrier, queue) -> None:
    """One job: open the store, create a run, log ITERATIONS batches of len(KEYS) metrics."""
    try:
        from dpnlab.store import tracking as t
        barrier.wait(timeout=120)                 # all four open the fresh store at once
        t0 = time.monotonic()
        tr = t.Tracker(uri, "stress", artifacts=art)
        run_id = tr.start(f"w{idx}", {f"p{k}": str(k) for k in range(60)}, {"writer": str(idx)})
        t1 = time.monotonic()
        barrier.wait(timeout=120)                 # and log at the same time
        for s in range(ITERATIONS):
            tr.log_metrics({k: idx * 1e6 + s * 10 + j for j, k in enumerate(KEYS)}, step=s)
        tr.set_tags({"status": "finished"})
        tr.finish()
        queue.put({"idx": idx, "run_id": run_id, "open_s": t1 - t0, "log_s": time.monotonic() - t1,
                   "retries": t.RETRIES["count"]})
    except BaseException as err:  # report, never hang the parent
        queue.put({"idx": idx, "error": f"{type(err).__name__}: {err}"})
        raise


@pytest.mark.parametrize("cache", ["fresh", pytest.param("off", marks=pytest.mark.slow)])
def test_four_writers_fresh_store_lose_nothing(tmp_path: Path, monkeypatch, cache: str):
    """cache=fresh: the four also race to build the schema template; off: to migrate the file."""
    monkeypatch.setenv("DPNLAB_CACHE_DIR", str(tmp_path / "cache") if cache == "fresh" else "off")
    db = tmp_path / "store" / "mlflow.db"
    uri = f"sqlite:///{db}"
    ctx = mp.get_context("spawn")                # like joblib/loky and submitit: fresh interpreters
    barrier, queue = ctx.Barrier(WRITERS), ctx.Queue()
    procs = [ctx.Process(target=_writer, args=(uri, str(tmp_path / "art"), i, barrier, queue))
             for i in range(WRITERS)]
    t0 = time.monotonic()
    for p in procs:
        p.start()
    results = [queue.get(timeout=400) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    wall = time.monotonic() - t0
    errors = [r for r in results if "error" in r]
    assert not errors, errors
    assert [p.exitcode for p in procs] == [0] * WRITERS

    retries = sum(r["retries"] for r in results)
    print(f"\n{WRITERS} writers x {ITERATIONS} batches x {len(KEYS)} metrics: wall {wall:.1f}s, "
          f"lock retries {retries}, per writer open/log s: "
          + ", ".join(f"{r['open_s']:.1f}/{r['log_s']:.1f}" for r in sorted(results, key=lambda r: r["idx"])))

    # Count straight from the file: nothing lost, nothing duplicated.
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        runs = dict(con.execute("select run_uuid, status from runs").fetchall())
        assert len(con.execute("select experiment_id from experiments where name='stress'").fetchall()) == 1
        for r in results:
            assert runs[r["run_id"]] == "FINISHED"
            rows = con.execute("select key, step, value from metrics where run_uuid=?", (r["run_id"],)).fetchall()
            assert len(rows) == ITERATIONS * len(KEYS), (r["idx"], len(rows))
            for j, key in enumerate(KEYS):
                got = sorted((step, value) for k, step, value in rows if k == key)
                assert got == [(s, r["idx"] * 1e6 + s * 10 + j) for s in range(ITERATIONS)], (r["idx"], key)
            n_params = con.execute("select count(*) from params where run_uuid=?", (r["run_id"],)).fetchone()[0]
            assert n_params == 60
    finally:
        con.close()
    assert len(runs) == WRITERS


def test_retry_backs_off_on_locked_and_only_on_locked(monkeypatch):
    monkeypatch.setattr(tracking.time, "sleep", lambda s: None)
    before = tracking.RETRIES["count"]
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 4:
            raise RuntimeError("(sqlite3.OperationalError) database is locked")
        return "ok"

    assert tracking._retry(flaky, "test") == "ok"
    assert len(calls) == 4 and tracking.RETRIES["count"] - before == 3

    def broken():
        raise RuntimeError("no such table: runs")

    with pytest.raises(RuntimeError, match="no such table"):
        tracking._retry(broken, "test")


def _hold_lock(db: str, held, release) -> None:
    from dpnlab.store.sqlite_store import store_lock
    with store_lock(Path(db)):
        held.set()
        release.wait(30)


def test_store_lock_is_exclusive_between_processes(tmp_path: Path):
    db = tmp_path / "mlflow.db"
    ctx = mp.get_context("spawn")
    held, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold_lock, args=(str(db), held, release))
    p.start()
    try:
        assert held.wait(60)
        t0 = time.monotonic()
        import threading
        threading.Timer(1.0, release.set).start()
        with sqlite_store.store_lock(db):
            waited = time.monotonic() - t0
        assert waited >= 0.9, f"lock acquired after {waited:.2f}s while another process held it"
    finally:
        release.set()
        p.join(30)
    assert p.exitcode == 0
