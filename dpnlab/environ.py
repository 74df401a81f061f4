"""Environment variables set for a block and put back after it.

A spawned worker copies the environment as it starts, and MLflow reads its retry settings
from it: both are set by changing ``os.environ`` around the call. The lowest layer of dpnlab
(it imports nothing of ours).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping


@contextlib.contextmanager
def set_environ(values: Mapping[str, str]) -> Iterator[None]:
    """``os.environ`` with ``values`` set for the block; each variable is put back as it was
    after it (unset where it was unset), whatever ends the block."""
    saved = {k: os.environ.get(k) for k in values}
    try:
        os.environ.update(values)
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
