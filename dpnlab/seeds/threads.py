"""Seeds updated side by side: a small pool of threads with one torch thread each
(``learn.parallel_seeds``, :func:`dpnlab.seeds.precision.resolve_parallel`; used by :mod:`dpnlab.seeds.group`).

Why threads and not processes: a seed's agent, memory and optimiser live in the group's
process, and torch releases the GIL inside its ops, so two updates on two threads use two cores
with nothing copied. Why a pool of our own and not ``concurrent.futures.ThreadPoolExecutor``:
its threads are joined at interpreter exit, so a stop (Ctrl-C/SIGTERM) in the middle of a
minute-long update would wait for it; here the update in flight is cancelled (below).
"""

from __future__ import annotations

import ctypes
import queue
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Any

import torch


class Cancelled(BaseException):
    """Raised inside a :class:`SeedThreads` thread by :meth:`SeedThreads.close` to end its update."""


class SeedThreads:
    """``n`` threads, one torch thread each, that run the seeds' updates side by side.

    torch releases the GIL inside its ops, so two updates on two threads use two cores. On a
    stop (Ctrl-C/SIGTERM lands in the main thread, waiting on a result) the group is closed with
    updates still running here: :meth:`close` raises :class:`Cancelled` in each busy thread (it
    takes effect when the torch op in progress returns) and joins them, so the process never
    exits with a thread inside torch (which aborts it: "terminate called without an active
    exception"). The runs end at their last checkpoint, as a stop of a single run does."""

    def __init__(self, n: int):
        self.n = n
        self._tasks: queue.SimpleQueue = queue.SimpleQueue()
        self._busy: dict[int, bool] = {}
        self._closed = False
        self._lock = threading.Lock()   # a task starts, or the pool closes: never both unseen by the other
        ready = threading.Barrier(n + 1)
        self._threads = [threading.Thread(target=self._work, args=(ready,), name=f"dpnlab-seed-{k}", daemon=True)
                         for k in range(n)]
        for t in self._threads:
            t.start()
        ready.wait()   # every thread has its one torch thread before any work is handed out

    def _work(self, ready: threading.Barrier) -> None:
        torch.set_num_threads(1)   # this thread's own OpenMP setting; the main thread keeps its own
        ready.wait()
        me = threading.get_ident()
        try:
            while True:
                task = self._tasks.get()
                if task is None:
                    return
                fn, future = task
                with self._lock:
                    start = not self._closed and future.set_running_or_notify_cancel()
                    self._busy[me] = start
                if start:
                    try:
                        future.set_result(fn())
                    except BaseException as err:   # delivered to the caller by Future.result()
                        future.set_exception(err)
                    finally:
                        self._busy[me] = False
        except Cancelled:   # landed between two tasks
            return

    def map(self, fns: Sequence[Callable[[], Any]]) -> list[Future]:
        futures = []
        for fn in fns:
            future: Future = Future()
            self._tasks.put((fn, future))
            futures.append(future)
        return futures

    def close(self, timeout: float = 30.0) -> None:
        """End the threads: idle ones at once, busy ones at their next return from torch."""
        for _ in range(self.n):
            self._tasks.put(None)
        with self._lock:
            self._closed = True      # tasks still queued are not started
            for t in self._threads:
                if t.is_alive() and self._busy.get(t.ident):
                    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(t.ident), ctypes.py_object(Cancelled))
        for t in self._threads:
            t.join(timeout)
