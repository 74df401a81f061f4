"""The exceptions that cross layers: each names one way a run or a command ends early.

The lowest layer of dpnlab (it imports nothing of ours), so any module may raise or catch them;
every module imports them from here.
"""

from __future__ import annotations

import errno
import shutil
from pathlib import Path


class ConfigError(ValueError):
    """A user-facing, one-line configuration problem (the CLI exits with code 2)."""


class Diverged(RuntimeError):
    """Learning blew up: NaN/inf or exploding values. Carries the reason for the run's tag."""

    def __init__(self, reason: str, iteration: int | None = None):
        super().__init__(reason)
        self.reason, self.iteration = reason, iteration


class DemoError(ValueError):
    """A demonstration file that cannot be used; one line naming the file."""


class RunBusy(Exception):
    """The run dir is held by a live process."""


class InputError(Exception):
    """A problem with the user's input: one line, exit code 2, nothing written."""


class NoSpace(OSError):
    """A write the disk has no room for: its line names the path, the space the write needs
    (where it is known) and the space free there."""

    def __init__(self, path: str | Path, need: int | None = None):
        free = free_bytes(Path(path))
        needs = f"needs about {size_text(need)}, " if need else ""
        there = f"{size_text(free)} free there" if free is not None else "the free space is unknown"
        super().__init__(errno.ENOSPC, f"no space left on device for {path} ({needs}{there})", str(path))
        self.path, self.need, self.free = Path(path), need, free

    def __str__(self) -> str:
        return str(self.strerror)


def free_bytes(path: Path) -> int | None:
    """Bytes free to this user on the filesystem of ``path`` (its nearest existing folder)."""
    path = Path(path)
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None


def size_text(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if n < 1000:
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} EB"


_FULL = ("no space left on device", "database or disk is full", "disk quota exceeded")


def no_space_left(err: BaseException) -> bool:
    """Whether ``err`` (or what caused it) is a full disk: ENOSPC/EDQUOT, or sqlite's SQLITE_FULL."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if any(text in str(err).lower() for text in _FULL):
            return True
        err = err.__cause__ or err.__context__
    return False
