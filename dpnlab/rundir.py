"""What a run's dir holds, by name, and the few ways dpnlab writes files there.

Every module that reads or writes a run dir (a sweep's dir, a group job's dir) names its files
from here, so the layout is declared once:

    <run dir>/checkpoint.pt        the run's state at its last iteration boundary
              checkpoint-<i>.pt    the state after iteration i (keep_checkpoints)
              job.json             written before the MLflow run is made, again with its id
              summary.json         the job's result (the sweep table reads it)
              run.lock             held (flock) by the process running the run
              rollout.png          the greedy episode's strip; rollout/ the rollout command's pictures
              .hydra/  <job>.log   Hydra's own files
    <group dir>/group.json         {"group", "seeds", "dirs"}; one seed<s>/ per seed, each a run dir
    <sweep dir>/parent.json        the sweep's parent MLflow run

The helpers are those several layers need: a file written whole or not at all, an exclusive
lock that a dead process cannot leave behind, the reason a path cannot be written, a fresh
timestamped output folder. The lowest layer of dpnlab: it imports nothing of ours.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover  (Windows: no flock; the locks are no-ops there)
    fcntl = None

CHECKPOINT = "checkpoint.pt"
PARTIAL = "tmp*.tmp"        # a write cut by kill -9 (atomic_path's and keep_copy's temp files)
# {"run_id" (null until the run exists), "tracking_uri", "runs_root", "config" (as a checkpoint holds it)}
JOB = "job.json"
SUMMARY = "summary.json"
LOCK = "run.lock"
ROLLOUT_STRIP = "rollout.png"
ROLLOUT = "rollout"         # the folder of `dpnlab rollout`/`gradcam`'s pictures
HYDRA = ".hydra"
GROUP = "group.json"
SEED_DIRS = "seed*"         # a group dir's seed dirs (glob)
PARENT = "parent.json"      # {"run_id", "tracking_uri", "experiment"}


def kept_name(iteration: int) -> str:
    """The kept checkpoint of a completed iteration (``keep_checkpoints``)."""
    return f"checkpoint-{iteration}.pt"


def seed_dir_name(seed: int) -> str:
    """A group dir's folder of one seed's run."""
    return f"seed{seed}"


def job_log(job_name: str) -> str:
    """Hydra's log file of a job, in its run dir."""
    return f"{job_name}.log"


# ---------------------------------------------------------------------------------- writing
def file_mode() -> int:
    """The mode a plain ``open(path, "w")`` would give a new file (0o666 less the umask).

    ``mkstemp`` creates its files 0600; renamed into place they would keep that, and a team
    sharing a run or a demo folder could not read each other's files."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temp file beside ``path`` for the block to write; renamed over ``path`` when the block
    ends, removed when it raises. A reader, or a resume after ``kill -9``, finds the old file or
    the new one, never half of one (a rename within a folder is atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, suffix=suffix)
    tmp = Path(name)
    try:
        try:
            os.fchmod(fd, file_mode())
        finally:
            os.close(fd)
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------- locks
@contextlib.contextmanager
def file_lock(path: Path, wait: float = 0.0, mode: int = 0o666) -> Iterator[int | None]:
    """An exclusive ``flock`` on ``path`` (created) for the block. The kernel drops it when the
    process dies (``kill -9`` included), so a stale lock file never blocks anyone. Held by
    another process: ``BlockingIOError`` at once, or with ``wait`` seconds a ``TimeoutError``
    once they have passed. Yields the open file descriptor; None (and no lock) where ``fcntl``
    is missing (Windows)."""
    if fcntl is None:  # pragma: no cover
        yield None
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, mode)
    try:
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait:
                    raise
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{path} held for over {wait:.0f}s") from None
                time.sleep(0.05)
        yield fd
    finally:
        os.close(fd)   # releases the lock


def lock_held(path: Path) -> bool:
    """Whether another live process holds ``path`` (:func:`file_lock`); False where there is no
    such file (or no ``flock``)."""
    if fcntl is None:  # pragma: no cover
        return False
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------- places
def existing_parent(path: Path) -> Path:
    """``path`` itself if it exists, else its nearest folder (or file) above that does."""
    path = Path(path)
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def writable_target(path: Path) -> str | None:
    """Why ``path`` (a file or folder to be created) cannot be written, or None: checked before
    the work that would write it starts."""
    path = Path(path).expanduser()
    if path.exists():
        return None if os.access(path, os.W_OK) else "not writable"
    parent = existing_parent(path.parent)
    if not parent.is_dir():
        return f"{parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{parent} is not writable"
    return None


def stamped_dir(parent: Path) -> Path:
    """A folder in ``parent`` named by the time now that does not exist yet (``-1``, ``-2`` ...
    after the name when two commands start in the same second)."""
    base = Path(parent) / time.strftime("%Y%m%d-%H%M%S")
    path, n = base, 1
    while path.exists():
        path, n = base.with_name(f"{base.name}-{n}"), n + 1
    return path
