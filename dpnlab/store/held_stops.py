"""Stops held out of store calls: the one piece of state a signal handler and the store share.

A stop (SIGINT/SIGTERM) must never be raised inside a store call: an exception thrown into
sqlalchemy mid-write leaves its connection holding sqlite's lock (kept alive by the
traceback), and every later write of the process then gets "database is locked" for minutes.
dpnlab.jobs.ending holds a signal that lands inside :func:`store_call` and
delivers it through ``STORE["deliver"]`` when the outermost call has returned; once a stop is
under way (``stop_by``) a busy store is retried until that deadline only.

Below :mod:`dpnlab.store.tracking` (which wraps every store call in :func:`store_call`) and
:mod:`dpnlab.jobs.ending` (whose handlers hold and deliver the stop); it imports nothing,
so the CLI installs its handlers without loading MLflow.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

STORE: dict = {"depth": 0, "held": False, "deliver": None, "stop_by": None}


@contextlib.contextmanager
def store_call() -> Iterator[None]:
    """A call into the MLflow store: a stop arriving inside waits until it has returned."""
    STORE["depth"] += 1
    try:
        yield
    finally:
        STORE["depth"] -= 1
        if STORE["depth"] == 0 and STORE["held"] and STORE["deliver"] is not None:
            STORE["deliver"]()      # raises the held stop here, at a safe point


def in_store_call() -> bool:
    return STORE["depth"] > 0


