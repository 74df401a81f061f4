"""S environments, one per seed, stepped in lockstep: in this process, or one worker process each.

``dpnlab train seeds=[0,1,2]`` trains S independent agents of one config in one process; each
seed has its own env. :class:`SeedEnvs` holds them and steps them together: in-process one after
another (the reacher: a step costs well under a millisecond, a process round trip more), or
with ``processes=True`` one spawned worker process per env, all stepping at once (the MuJoCo
cloth tasks: ~0.1-0.3 s of simulation and rendering per step, so S envs take about the time of
one where cores are free). :func:`wants_processes` says which.

Why not ``gymnasium.vector.AsyncVectorEnv``: it steps every env on each call (an env whose
episode is over would need a dummy action: for a cloth env a full, wasted pick-and-drop), and it
merges the per-env ``info`` dicts into arrays with ``_key`` masks, so the info that comes back is
not the dict the env returned (``unstable_reason`` appears only on unstable steps, for one).
The pool here is a few Pipe-based workers: each step sends the action only to the envs that have
one and returns exactly what ``env.step`` returned.

Workers are started with the ``spawn`` context (a forked child cannot set up EGL once the parent
has rendered a cloth env), so every ``env_fn`` is pickled (with cloudpickle: lambdas and
``functools.partial(dpnlab.envs.make_env, cfg)`` both work; the child imports the modules the
function comes from). ``MUJOCO_GL`` and ``PYOPENGL_PLATFORM`` are passed on as the parent has
them, BLAS/OpenMP threads are 1 unless the parent's environment sets them. Workers ignore
SIGINT (the parent handles Ctrl-C and closes them), exit when their pipe closes (the parent
died), are daemons, and an exception inside one is raised in the parent as
:class:`EnvWorkerError` naming the env, the original exception as its ``__cause__`` where it
could be pickled, its traceback in the message; the pool is then closed.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from dpnlab.environ import set_environ

__all__ = ["EnvWorkerError", "SeedEnvs", "wants_processes"]

StepResult = tuple[np.ndarray, float, bool, bool, dict]

#: environment variables a worker gets from the parent as they are there at start
PASSED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "MUJOCO_EGL_DEVICE_ID", "EGL_DEVICE_ID")
#: thread pools a worker limits to 1 unless the parent's environment sets them
ONE_THREAD = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
_START_TIMEOUT_S = 300.0  # spawn + imports (torch, with make_env) + env construction, per pool
_CLOSE_TIMEOUT_S = 10.0


class EnvWorkerError(RuntimeError):
    """An env's worker process raised, or died; the message names the env."""


def wants_processes(env: gym.Env) -> bool:
    """True for envs slow enough to deserve a worker process each: the MuJoCo cloth tasks.

    A step of the reacher costs far less than a process round trip, so it stays in-process.
    (Decided by class: an env is a cloth env when its unwrapped class derives from
    ``dpnlab_tasks.cloth.base.ClothEnv``, or sets ``metadata["dpnlab_slow"] = True``.)"""
    inner = getattr(env, "unwrapped", env)
    flag = getattr(inner, "metadata", {}).get("dpnlab_slow")
    if flag is not None:
        return bool(flag)
    base = sys.modules.get("dpnlab_tasks.cloth.base")  # not imported: it cannot be a cloth env
    return base is not None and isinstance(inner, base.ClothEnv)


def _env_name(env: Any) -> str:
    spec = getattr(env, "spec", None)
    if spec is not None and getattr(spec, "id", None):
        return str(spec.id)
    return type(getattr(env, "unwrapped", env)).__name__


@contextlib.contextmanager
def _spawn_start_method(ctx) -> Iterator[None]:
    """The process-wide start method reads ``spawn`` while our workers start.

    A spawned child is told the parent's *global* start method and sets it first thing
    (``multiprocessing.spawn.prepare``). Inside a joblib/loky worker that is ``loky``, a context
    the bare child does not know: it died with ``ValueError: cannot find context for 'loky'``
    before our code ran (a cloth seed group in any joblib sweep). Starting our workers through
    ``ctx`` is not enough, so the default context points at ``spawn`` for the duration of
    ``Process.start`` and is put back after (the launcher's own pool keeps its method)."""
    default = mp.context._default_context   # no public setter that can be undone for 'loky'
    saved = default._actual_context
    default._actual_context = ctx
    try:
        yield
    finally:
        default._actual_context = saved


def _worker(index: int, conn, payload: bytes, env_vars: dict[str, str]) -> None:
    """One env in its own process: ('reset', seed) / ('step', action) / ('close', None)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.update(env_vars)
    env = None

    def send_error(where: str, exc: BaseException) -> None:
        try:
            blob = pickle.dumps(exc)
        except Exception:  # noqa: BLE001 - unpicklable exception: the text still goes
            blob = None
        conn.send(("error", (where, f"{type(exc).__name__}: {exc}", traceback.format_exc(), blob)))

    try:
        import cloudpickle

        env = cloudpickle.loads(payload)()
        conn.send(("ready", _env_name(env)))
    except BaseException as exc:  # noqa: BLE001
        send_error("creating the env", exc)
        conn.close()
        return
    try:
        while True:
            try:
                cmd, arg = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                break
            if cmd == "close":
                break
            try:
                if cmd == "reset":
                    obs, _info = env.reset(seed=arg)
                    conn.send(("ok", obs))
                elif cmd == "step":
                    conn.send(("ok", env.step(arg)))
                else:
                    raise ValueError(f"unknown command {cmd!r}")
            except BaseException as exc:  # noqa: BLE001
                send_error(f"{cmd}({arg!r})", exc)
    finally:
        try:
            env.close()
        except Exception:  # noqa: BLE001 - closing on the way out
            pass
        try:
            conn.send(("closed", None))
        except (OSError, ValueError, BrokenPipeError):
            pass
        conn.close()


class SeedEnvs:
    """S envs (one per seed), stepped in lockstep; in-process, or one worker process each.

    ``reset(seeds)`` resets every env (``env_i.reset(seed=seeds[i])``) and returns the
    observations; ``step(actions)`` steps env i with ``actions[i]`` and returns
    ``(obs, reward, terminated, truncated, info)`` exactly as ``env_i.step`` returns it, or
    ``None`` where ``actions[i] is None`` (that env is not touched). ``seconds`` is the wall
    time spent inside reset/step so far. In-process, an env's exception propagates as it is;
    in a worker it becomes :class:`EnvWorkerError`. Use as a context manager or call
    :meth:`close`."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], processes: bool = False):
        if len(env_fns) == 0:
            raise ValueError("SeedEnvs needs at least one env_fn")
        self.n = len(env_fns)
        self.processes = bool(processes)
        self.seconds = 0.0
        self.names: list[str] = [f"env {i}" for i in range(self.n)]
        self._envs: list[gym.Env] = []
        self._procs: list[mp.process.BaseProcess] = []
        self._conns: list = []
        self._closed = False
        if not self.processes:
            for fn in env_fns:
                self._envs.append(fn())
            self.names = [f"env {i} ({_env_name(e)})" for i, e in enumerate(self._envs)]
            return
        self._start(env_fns)

    # ------------------------------------------------------------------ processes
    def _start(self, env_fns: Sequence[Callable[[], gym.Env]]) -> None:
        import cloudpickle

        payloads = []
        for i, fn in enumerate(env_fns):
            try:
                payloads.append(cloudpickle.dumps(fn))
            except Exception as exc:
                raise EnvWorkerError(f"env {i}: its env_fn cannot be pickled for a worker process "
                                     f"({type(exc).__name__}: {exc})") from exc
        env_vars = {k: os.environ[k] for k in PASSED_ENV if k in os.environ}
        env_vars.update({k: os.environ.get(k, "1") for k in ONE_THREAD})
        ctx = mp.get_context("spawn")
        try:
            # a spawned child copies the environment at start: limit its thread pools before
            # it imports numpy (os.environ.update in the worker comes too late for that)
            with set_environ({k: env_vars[k] for k in ONE_THREAD}), _spawn_start_method(ctx):
                for i, payload in enumerate(payloads):
                    parent, child = ctx.Pipe(duplex=True)
                    proc = ctx.Process(target=_worker, args=(i, child, payload, env_vars),
                                       name=f"dpnlab-seed-env-{i}", daemon=True)
                    proc.start()
                    child.close()  # the worker's end lives in the worker only: EOF when it dies
                    self._procs.append(proc)
                    self._conns.append(parent)
        except BaseException:
            self.close()
            raise
        names = self._gather(range(self.n), timeout=_START_TIMEOUT_S, kind="ready")
        self.names = [f"env {i} ({names[i]})" for i in range(self.n)]

    def _recv(self, i: int, timeout: float | None):
        """One message from worker i; EnvWorkerError if it died or timed out."""
        conn, proc = self._conns[i], self._procs[i]
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                if conn.poll(1.0):
                    return conn.recv()
            except (EOFError, OSError):
                proc.join(1.0)
                raise EnvWorkerError(f"{self.names[i]}: its worker process died "
                                     f"(exit code {proc.exitcode})") from None
            if not proc.is_alive() and not conn.poll(0):
                raise EnvWorkerError(f"{self.names[i]}: its worker process died "
                                     f"(exit code {proc.exitcode})")
            if deadline is not None and time.monotonic() > deadline:
                raise EnvWorkerError(f"{self.names[i]}: no answer from its worker process "
                                     f"within {timeout:.0f} s")

    def _gather(self, indices, timeout: float | None = None, kind: str = "ok") -> dict:
        """Answers of the workers in ``indices``; every one is read before an error is raised
        (the pipes stay in step), then the pool is closed and the first error raised."""
        out, error = {}, None
        for i in indices:
            try:
                tag, val = self._recv(i, timeout)
            except EnvWorkerError as exc:
                error = error or exc
                continue
            if tag == kind:
                out[i] = val
            elif tag == "error":
                where, text, tb, blob = val
                cause = None
                if blob is not None:
                    try:
                        cause = pickle.loads(blob)
                    except Exception:  # noqa: BLE001 - the text is enough
                        cause = None
                exc = EnvWorkerError(f"{self.names[i]} raised in its worker process while "
                                     f"{where}: {text}\n"
                                     f"--- worker traceback ---\n{tb}")
                exc.__cause__ = cause
                error = error or exc
            else:
                error = error or EnvWorkerError(f"{self.names[i]}: unexpected answer {tag!r}")
        if error is not None:
            self.close()
            raise error
        return out

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("SeedEnvs is closed")

    # ------------------------------------------------------------------ the API
    def reset(self, seeds: Sequence[int | None]) -> list[np.ndarray | None]:
        """The observation of each env after ``env_i.reset(seed=seeds[i])``; an env whose seed is
        None is left alone (None there): a finished or diverged seed's cloth env costs a full
        reset of the simulation for nothing."""
        self._check_open()
        if len(seeds) != self.n:
            raise ValueError(f"reset: {len(seeds)} seeds for {self.n} envs")
        t = time.perf_counter()
        try:
            if not self.processes:
                return [None if s is None else env.reset(seed=int(s))[0] for env, s in zip(self._envs, seeds)]
            wanted = [i for i, s in enumerate(seeds) if s is not None]
            for i in wanted:
                self._conns[i].send(("reset", int(seeds[i])))
            got = self._gather(wanted)
            return [got.get(i) for i in range(self.n)]
        finally:
            self.seconds += time.perf_counter() - t

    def step(self, actions: Sequence[int | None]) -> list[StepResult | None]:
        """``env_i.step(actions[i])`` for every i whose action is not None (None there)."""
        self._check_open()
        if len(actions) != self.n:
            raise ValueError(f"step: {len(actions)} actions for {self.n} envs")
        t = time.perf_counter()
        try:
            out: list[StepResult | None] = [None] * self.n
            if not self.processes:
                for i, (env, a) in enumerate(zip(self._envs, actions)):
                    if a is not None:
                        out[i] = env.step(a)
                return out
            active = [i for i, a in enumerate(actions) if a is not None]
            for i in active:
                self._conns[i].send(("step", actions[i]))
            got = self._gather(active)
            for i in active:
                out[i] = got[i]
            return out
        finally:
            self.seconds += time.perf_counter() - t

    def close(self) -> None:
        """Close every env; in process mode stop and reap every worker (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for env in self._envs:
            env.close()
        self._envs = []
        for conn, proc in zip(self._conns, self._procs):
            if proc.is_alive():
                try:
                    conn.send(("close", None))
                except (OSError, ValueError, BrokenPipeError):
                    pass
        deadline = time.monotonic() + _CLOSE_TIMEOUT_S
        for proc in self._procs:
            proc.join(max(0.0, deadline - time.monotonic()))
        for proc in self._procs:
            if proc.is_alive():
                proc.terminate()
                proc.join(2.0)
            if proc.is_alive():
                proc.kill()
                proc.join(2.0)
        for conn in self._conns:
            conn.close()
        for proc in self._procs:
            try:
                proc.close()
            except ValueError:  # still running after kill: nothing more to do here
                pass
        self._procs, self._conns = [], []

    def __enter__(self) -> SeedEnvs:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def __repr__(self) -> str:
        mode = "processes" if self.processes else "in-process"
        return f"SeedEnvs(n={self.n}, {mode}, {', '.join(self.names)})"
