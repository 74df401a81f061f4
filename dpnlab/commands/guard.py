"""How a run ends: signals, the one guard around the phases of a tracked run, the run dir lock.

Once an MLflow run exists, every way out of it must leave it with a true status, or the store
shows it RUNNING forever. :func:`ended_run` is the single guard around all phases after
``Tracker.start`` (demo initialisation, iterations, evaluation, the rollout strip, artifact
upload): FINISHED, FAILED (reason in the ``error`` or ``diverged`` tag) or KILLED, with the
phase it ended in as the ``ended_in`` tag.

SIGTERM (``kill``, Slurm, systemd, ``docker stop``) is turned into the same exception as
Ctrl-C (:class:`Interrupted`, a ``KeyboardInterrupt``), so both take one path: run KILLED,
the last checkpoint (written atomically at iteration boundaries) stays valid, one line on
stderr, exit 128 + signal number (130 / 143).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from types import FrameType

log = logging.getLogger("dpnlab")

LOCK = "run.lock"      # in a run's output dir: held (flock) by the process running it


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived. ``exit_code`` is the shell's convention, 128 + signal."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.run_id: str | None = None
        self.out_dir: Path | None = None

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


_STATE: dict[str, int] = {"deferring": 0, "pending": 0}


def _handler(signum: int, frame: FrameType | None) -> None:
    if _STATE["deferring"]:            # ending the run right now: note it, do not interrupt the cleanup
        _STATE["pending"] = _STATE["pending"] or signum
        return
    raise Interrupted(signum)


@contextlib.contextmanager
def signal_handlers() -> Iterator[None]:
    """Inside, SIGINT and SIGTERM raise :class:`Interrupted` in the main thread (no-op in other
    threads); the previous handlers come back at the end (``main`` is also called in-process)."""
    old = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _handler)
    except ValueError:   # not the main thread (a launcher's worker thread): keep the defaults
        pass
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """Signals arriving inside are noted and dropped: the block ends a run (its status and
    tags), and a second Ctrl-C must not cut that in half. The process exits right after."""
    _STATE["deferring"] += 1
    try:
        yield
    finally:
        _STATE["deferring"] -= 1
        if not _STATE["deferring"] and _STATE["pending"]:
            log.info("%s while ending the run: ignored", signal.Signals(_STATE["pending"]).name)
            _STATE["pending"] = 0


def interrupted_line(err: KeyboardInterrupt) -> tuple[str, int]:
    """The one stderr line for a stop by signal, and the exit code."""
    name = err.name if isinstance(err, Interrupted) else "SIGINT"
    code = err.exit_code if isinstance(err, Interrupted) else 130
    run_id, out_dir = getattr(err, "run_id", None), getattr(err, "out_dir", None)
    if run_id:
        resumable = out_dir and any((Path(out_dir) / f).is_file() for f in ("checkpoint.pt", "group.json"))
        where = f"; resume: dpnlab train resume={out_dir}" if resumable else ""
        return f"dpnlab: interrupted ({name}): MLflow run {run_id} marked KILLED{where}", code
    return f"dpnlab: interrupted ({name})", code


class Phase:
    """The phase a run is in, for the ``ended_in`` tag (and the tests that stop it there)."""

    def __init__(self) -> None:
        self.name = "start"

    def __call__(self, name: str) -> None:
        self.name = name


class PhaseProgress:
    """Wraps :class:`dpnlab.console.RunProgress`: after an iteration's last training episode
    only its greedy evaluation is left, so the phase becomes ``evaluation`` there."""

    def __init__(self, progress, phase: Phase, episodes: int):
        self._p, self._phase, self._episodes = progress, phase, episodes

    def episode(self, index: int, avg_reward: float) -> None:
        self._p.episode(index, avg_reward)
        if index + 1 >= self._episodes:
            self._phase("evaluation")

    def __getattr__(self, name: str):
        return getattr(self._p, name)


@contextlib.contextmanager
def ended_run(tracker, out_dir: Path, phase: Phase) -> Iterator[None]:
    """The guard: whatever leaves the block ends the tracker's MLflow run (once it has one, see
    ``Tracker.start``/``attach``, both called inside) with its true status."""
    from dpnlab.metrics import Diverged
    status, tags = "FAILED", {"status": "failed"}
    try:
        yield
        status, tags = "FINISHED", {"status": "finished"}
    except Diverged as err:
        tags = {"status": "diverged", "diverged": err.reason, "diverged_iteration": str(err.iteration)}
        raise
    except KeyboardInterrupt as err:
        status, tags = "KILLED", {"status": "killed",
                                  "killed_by": err.name if isinstance(err, Interrupted) else "SIGINT"}
        err.run_id, err.out_dir = tracker.run_id, out_dir
        raise
    except BaseException as err:
        tags["error"] = f"{type(err).__name__}: {err}".splitlines()[0][:500] if str(err) else type(err).__name__
        raise
    finally:
        tags["ended_in"] = phase.name
        if tracker.run_id is not None:
            with deferred_signals():
                _end(tracker, status, tags)


def _end(tracker, status: str, tags: dict[str, str]) -> None:
    try:
        tracker.set_tags(tags)
    except Exception as err:   # the status matters more than the tags
        log.warning("could not tag run %s: %s", tracker.run_id, err)
    try:
        tracker.finish(status)
    except Exception as err:
        print(f"dpnlab: warning: could not mark MLflow run {tracker.run_id} {status}: {err}", file=sys.stderr)


# ---------------------------------------------------------------------------------- run dir lock
class RunBusy(Exception):
    """The run dir is held by a live process."""


@contextlib.contextmanager
def run_dir_lock(out_dir: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``<run dir>/run.lock`` for as long as the run is alive: a second
    ``resume=`` of a live run would otherwise write the same steps into the same MLflow run.
    The kernel drops the lock when the process dies (kill -9 included), so a stale lock file
    never blocks a resume. No-op where ``fcntl`` is missing (Windows)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover
        yield
        return
    path = Path(out_dir) / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "another process"
            raise RunBusy(f"run dir {out_dir} is in use by a live run (pid {holder}): "
                          "wait for it to end or stop it first") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------- Hydra's run dir
HYDRA_FILES = {".hydra", LOCK}


def discard_hydra_dir(out_dir: Path, job_name: str) -> bool:
    """Remove a Hydra run dir that holds nothing but Hydra's own files (its ``.hydra/`` and the
    job log), and the empty folders above it up to the working directory: a command that stopped
    on a config error, or a resume whose output went to the checkpoint's dir, leaves no trace."""
    out_dir, cwd = Path(out_dir).resolve(), Path.cwd().resolve()
    if not out_dir.is_dir() or (out_dir / "checkpoint.pt").exists() or out_dir in (cwd, *cwd.parents):
        return False   # never the working directory (hydra.run.dir=.) or a folder above it
    names = {p.name for p in out_dir.iterdir()}
    if not names <= HYDRA_FILES | {f"{job_name}.log"}:
        return False
    shutil.rmtree(out_dir, ignore_errors=True)
    parent = out_dir.parent
    while parent != cwd and cwd in parent.parents:
        try:
            parent.rmdir()        # only when empty
        except OSError:
            break
        parent = parent.parent
    return True


def discard_own_dir(multirun: bool) -> None:
    """This invocation's Hydra run dir, when it holds only Hydra's files (single runs only: a
    sweep keeps every job's dir for its table)."""
    if multirun:
        return
    try:
        from hydra.core.hydra_config import HydraConfig
        hc = HydraConfig.get()
    except ValueError:   # outside @hydra.main
        return
    discard_hydra_dir(Path(hc.runtime.output_dir), hc.job.name)
