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
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType

from dpnlab.errors import Diverged, NoSpace, RunBusy
from dpnlab.rundir import CHECKPOINT, GROUP, HYDRA, JOB, LOCK, file_lock, job_log, lock_held
from dpnlab.store import held_stops

log = logging.getLogger("dpnlab")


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


STOP_SECONDS = 15.0   # how long ending the runs may retry a busy store once a stop is under way
STOP_LIMIT = 60.0     # after the first stop signal the process is gone within this, whatever it waits on
# deferring: inside deferred_signals (ending runs); pending: a stop held until a safe point;
# stopping: the signal of the stop under way (held or raised), so that a second one ends at once
_STATE: dict[str, int] = {"deferring": 0, "pending": 0, "stopping": 0}
_STORE_CODE = ("sqlalchemy.", "alembic.", "mlflow.store.", "mlflow.tracking.", "mlflow.utils.")


def _in_store(frame: FrameType | None) -> bool:
    """Whether the interrupted code is inside a store call: a :func:`dpnlab.store.held_stops.store_call`,
    or any frame of MLflow's store/sqlalchemy (a client call made outside the Tracker)."""
    if held_stops.in_store_call():
        return True
    while frame is not None:
        if frame.f_globals.get("__name__", "").startswith(_STORE_CODE):
            return True
        frame = frame.f_back
    return False


def _handler(signum: int, frame: FrameType | None) -> None:
    if _STATE["stopping"]:             # a second signal: the stop under way may be waiting on a busy store
        _exit_now(signum)
    _STATE["stopping"] = signum
    held_stops.STORE["stop_by"] = time.monotonic() + STOP_SECONDS
    if _STATE["deferring"] or _in_store(frame):
        _STATE["pending"] = signum     # delivered when the store call / the run's ending is over
        held_stops.STORE["held"] = True
        if not _STATE["deferring"] and not held_stops.in_store_call():
            signal.setitimer(signal.ITIMER_REAL, 0.02)   # MLflow code outside a store_call: poll for its end
        return
    raise Interrupted(signum)


def _poll(signum: int, frame: FrameType | None) -> None:
    """SIGALRM while a stop is held: deliver it once the code is out of the store."""
    if not _STATE["pending"]:
        return
    if _STATE["deferring"] or _in_store(frame):
        signal.setitimer(signal.ITIMER_REAL, 0.02)
        return
    _deliver()


def _deliver() -> None:
    """Raise the held stop (called at a safe point: no store call open, no run being ended)."""
    if _STATE["deferring"] or held_stops.in_store_call():
        return
    signum, _STATE["pending"] = _STATE["pending"], 0
    held_stops.STORE["held"] = False
    if signum:
        raise Interrupted(signum)


def _exit_now(signum: int, why: str = "again while stopping") -> None:
    """A second Ctrl-C/SIGTERM while the first is being handled, or a stop that took over
    :data:`STOP_LIMIT`: the process ends now (the last checkpoint is valid; runs not yet marked
    stay RUNNING and ``resume=`` continues them)."""
    os.write(2, (f"dpnlab: {signal.Signals(signum).name} {why}: exiting now "
                 "(runs not yet marked KILLED stay RUNNING; resume= continues them)\n").encode())
    os._exit(128 + signum)


class _Watch:
    """Counts SIGINT/SIGTERM as they arrive, in a thread (``signal.set_wakeup_fd``): the Python
    handler runs only when the main thread is back in Python, which a write blocked on a busy
    sqlite (its 20 s busy timeout, in C) delays. The second signal, or a stop still going after
    :data:`STOP_LIMIT`, ends the process at once."""

    def __init__(self) -> None:
        self._r, self._w = socket.socketpair()
        self._w.setblocking(False)
        self._old = signal.set_wakeup_fd(self._w.fileno(), warn_on_full_buffer=False)
        threading.Thread(target=self._run, name="dpnlab-signals", daemon=True).start()

    def _run(self) -> None:
        seen, first = 0, None
        with self._r:
            while True:
                self._r.settimeout(None if first is None else max(0.0, first[1] + STOP_LIMIT - time.monotonic()))
                try:
                    data = self._r.recv(64)
                except TimeoutError:
                    _exit_now(first[0], f"stop took over {STOP_LIMIT:.0f} s")
                except OSError:
                    return
                if not data:          # closed: the scope is over
                    return
                for signum in data:
                    if signum in (signal.SIGINT, signal.SIGTERM):
                        seen += 1
                        if seen >= 2:
                            _exit_now(signum)
                        first = (signum, time.monotonic())

    def close(self) -> None:
        signal.set_wakeup_fd(self._old)
        self._w.close()


def _reset() -> None:
    _STATE.update(pending=0, stopping=0)
    held_stops.STORE.update(held=False, stop_by=None)


def handlers_installed() -> bool:
    return signal.getsignal(signal.SIGTERM) is _handler


@contextlib.contextmanager
def signal_handlers() -> Iterator[None]:
    """Inside, SIGINT and SIGTERM raise :class:`Interrupted` in the main thread (no-op in other
    threads), never inside a store call (held until it returns: :func:`dpnlab.store.held_stops.store_call`);
    a second signal while the first is handled ends the process at once (exit 128 + signal).
    The previous handlers come back at the end (``main`` is also called in-process); nested
    (the job function inside ``main``), the outer one keeps them."""
    if handlers_installed():
        yield
        return
    old = {}
    try:
        for sig, fn in ((signal.SIGINT, _handler), (signal.SIGTERM, _handler), (signal.SIGALRM, _poll)):
            old[sig] = signal.signal(sig, fn)
    except ValueError:   # not the main thread (a launcher's worker thread): keep the defaults
        pass
    _reset()
    held_stops.STORE["deliver"] = _deliver if old else None
    watch = _Watch() if old else None
    try:
        yield
    finally:
        if watch is not None:
            watch.close()
            signal.setitimer(signal.ITIMER_REAL, 0)
        for sig, handler in old.items():
            signal.signal(sig, handler)
        held_stops.STORE["deliver"] = None
        _reset()


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """A block that ends a run (its status and tags): a signal arriving inside is held until the
    block is over; if a stop is already under way, a second signal ends the process at once
    (the stop's own writes are bounded by :data:`STOP_SECONDS` of retries on a busy store)."""
    _STATE["deferring"] += 1
    try:
        yield
    finally:
        _STATE["deferring"] -= 1
        if not _STATE["deferring"] and _STATE["pending"]:
            _deliver()


def interrupted_line(err: KeyboardInterrupt) -> tuple[str, int]:
    """The one stderr line for a stop by signal, and the exit code."""
    name = err.name if isinstance(err, Interrupted) else "SIGINT"
    code = err.exit_code if isinstance(err, Interrupted) else 130
    run_ids, out_dir = getattr(err, "run_ids", None) or [], getattr(err, "out_dir", None)
    if not run_ids and getattr(err, "run_id", None):
        run_ids = [err.run_id]
    if run_ids:
        where = f"; resume: dpnlab train resume={out_dir}" if _resumable(out_dir) else ""
        runs = f"run {run_ids[0]}" if len(run_ids) == 1 else f"runs {', '.join(run_ids)}"
        return f"dpnlab: interrupted ({name}): MLflow {runs} marked KILLED{where}", code
    return f"dpnlab: interrupted ({name})", code


def _resumable(out_dir: Path | None) -> bool:
    """``resume=<out_dir>`` continues it: a checkpoint, a group, or the start record of a run
    stopped before its first checkpoint (``job.json``)."""
    return bool(out_dir) and any((Path(out_dir) / f).is_file() for f in (CHECKPOINT, GROUP, JOB))


def no_space_line(err: NoSpace) -> str:
    """The one line of a full disk (without ``dpnlab: error:``): the path, the space, what to do."""
    out_dir = getattr(err, "out_dir", None)
    ended = "its MLflow run is marked FAILED; " if getattr(err, "run_ids", None) else ""
    then = f"resume: dpnlab train resume={out_dir}" if _resumable(out_dir) else "start it again"
    return f"{err}: {ended}free some space, then {then}"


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
        if tracker.run_id is not None:   # a group: every seed's guard adds its run (the stop line names all)
            ids = getattr(err, "run_ids", None) or []
            err.run_ids = [*ids, tracker.run_id] if tracker.run_id not in ids else ids
            err.run_id = err.run_ids[0]
        err.out_dir = out_dir
        raise
    except BaseException as err:
        tags["error"] = f"{type(err).__name__}: {err}".splitlines()[0][:500] if str(err) else type(err).__name__
        if isinstance(err, NoSpace):     # its line names the run dir to resume (a group's: the group's)
            err.out_dir = getattr(err, "out_dir", None) or out_dir
            if tracker.run_id is not None:
                err.run_ids = [*getattr(err, "run_ids", []), tracker.run_id]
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
@contextlib.contextmanager
def run_dir_lock(out_dir: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``<run dir>/run.lock`` for as long as the run is alive: a second
    ``resume=`` of a live run would otherwise write the same steps into the same MLflow run.
    The kernel drops the lock when the process dies (kill -9 included), so a stale lock file
    never blocks a resume (:func:`dpnlab.rundir.file_lock`). The lock file holds the pid."""
    path = Path(out_dir) / LOCK
    with contextlib.ExitStack() as held:
        try:
            fd = held.enter_context(file_lock(path))
        except BlockingIOError:
            try:
                holder = path.read_bytes()[:32].decode(errors="replace").strip()
            except OSError:
                holder = ""
            raise RunBusy(f"run dir {out_dir} is in use by a live run (pid {holder or 'another process'}): "
                          "wait for it to end or stop it first") from None
        if fd is not None:
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield


# ---------------------------------------------------------------------------------- Hydra's run dir
HYDRA_FILES = {HYDRA, LOCK}


def discard_hydra_dir(out_dir: Path, job_name: str) -> bool:
    """Remove a Hydra run dir that holds nothing but Hydra's own files (its ``.hydra/`` and the
    job log), and the empty folders above it up to the working directory: a command that stopped
    on a config error, or a resume whose output went to the checkpoint's dir, leaves no trace.
    A dir whose lock a live run holds is left alone: it is that run's (run dirs are named per
    process, ``-p<pid>``, but ``hydra.run.dir=`` may name one dir for two commands)."""
    out_dir, cwd = Path(out_dir).resolve(), Path.cwd().resolve()
    if not out_dir.is_dir() or (out_dir / CHECKPOINT).exists() or out_dir in (cwd, *cwd.parents):
        return False   # never the working directory (hydra.run.dir=.) or a folder above it
    names = {p.name for p in out_dir.iterdir()}
    if not names <= HYDRA_FILES | {job_log(job_name)} or lock_held(out_dir / LOCK):
        return False   # a live run's dir (one that shares this name), never ours to remove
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
