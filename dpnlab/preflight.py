"""Checks of what would fail *later* on this machine, made before any MLflow run or output exists.

:func:`dpnlab.config.validate` checks each value against its type and range, and the
contradictions that need nothing but the config (:func:`dpnlab.value_checks.check_values`). Some
configs are valid and still cannot run here: a device torch cannot open, a store that is
unreachable, a local memory larger than the machine's RAM, an artifact folder nobody can
write. Each of those used to pass validation and crash minutes later, leaving a FAILED (or
RUNNING) run behind. Here each becomes one :class:`ConfigError` line naming the key.

:func:`check_environment` looks at this machine (devices, memory, filesystem, network); only
the commands call it (``dpnlab train``, once the config to run is known: after ``resume=`` is
resolved).
"""

from __future__ import annotations

import math
import os
import sys
import urllib.error
import urllib.request
from pathlib import Path

from dpnlab.config import Config
from dpnlab.envs import make_env
from dpnlab.errors import ConfigError, size_text
from dpnlab.rundir import writable_target
from dpnlab.store.sqlite_store import sqlite_path
from dpnlab.store.tracking import default_uri, runs_root
from dpnlab.value_checks import gl_error

PROBE_SECONDS = 3.0           # one try at a tracking server (MLflow itself retries for minutes)
MEMORY_FRACTION = 0.9         # of the memory available now, for the local memory D


# ---------------------------------------------------------------------------------- this machine
def check_environment(cfg: Config, obs_shape: tuple[int, ...] | None = None) -> None:
    """Device, the task's renderer, memory, store and artifact location, checked before the run starts."""
    check_device(cfg.device)
    check_memory(cfg, obs_shape or probe_env(cfg))
    check_store(cfg.tracking.uri)
    check_artifacts(cfg.tracking.uri, cfg.tracking.artifacts)
    warn_threads(cfg.threads)


def check_device(name: str) -> None:
    import torch
    if name == "auto":
        return
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise ConfigError(f"device: {name!r} is not a device (auto, cpu, cuda, cuda:N or mps)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device: {name!r} requested but CUDA is not available (use device=auto or cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device: {name!r} but this machine has {torch.cuda.device_count()} CUDA device(s)")
    if dev.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if not (mps and mps.is_available()):
            raise ConfigError(f"device: {name!r} is not available here (MPS is Apple silicon's GPU; "
                              f"this is {sys.platform}): use device=auto or cpu")


def available_memory() -> int | None:
    """Bytes of memory available now (Linux: MemAvailable), or None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def probe_env(cfg: Config) -> tuple[int, ...]:
    """The task's env, made and reset once: its observation shape, and proof that what renders
    its observations works here. A cloth task renders with MuJoCo's OpenGL backend
    (``MUJOCO_GL``): a value MuJoCo does not know fails on import, one with no display (glfw on
    a server) on the first frame, each once the run had started."""
    try:
        env = make_env(cfg)
        try:
            env.reset(seed=0)
            return tuple(env.observation_space.shape)
        finally:
            env.close()
    except Exception as err:
        problem = gl_error(err, cfg.task.name)
        if problem is None:
            raise
        raise problem from None


def check_memory(cfg: Config, obs_shape: tuple[int, ...] | None) -> None:
    """D (or DQN's replay) is allocated up front as two uint8 image tensors: capacity × 2 × obs."""
    obs_shape = obs_shape or probe_env(cfg)
    if cfg.learn.update_every == "step":     # the same capacity rule as dpnlab.seed_run.Run
        key, capacity = "algo.replay", min(cfg.algo.replay, cfg.total_steps + cfg.learn.demo_samples)
    else:
        key, capacity = "learn.memory", cfg.learn.memory
    n_seeds = len(cfg.seeds) if cfg.seeds else 1    # a group holds one D per seed
    need = n_seeds * capacity * 2 * math.prod(obs_shape)
    have = available_memory()
    if have is not None and need > MEMORY_FRACTION * have:
        per = f"{n_seeds} seeds × " if n_seeds > 1 else ""
        raise ConfigError(f"{key}: D needs {size_text(need)} "
                          f"({per}{capacity} transitions × 2 × {math.prod(obs_shape)} B), "
                          f"more than the {size_text(have)} of memory available, got {capacity}")


def check_store(uri: str | None) -> None:
    """The store is reachable: a sqlite file that can be created, or a server that answers."""
    if not uri:
        uri = default_uri()
    db = sqlite_path(uri)
    if db is not None:
        if db.is_dir():
            raise ConfigError(f"tracking.uri: {db} is a folder, not a sqlite file")
        why = writable_target(db) or (writable_target(db.parent) if db.exists() else None)
        if why:
            raise ConfigError(f"tracking.uri: cannot create or write the store {db} ({why})")
        return
    if uri.startswith(("http://", "https://")):
        probe_server(uri)


def probe_server(uri: str, timeout: float = PROBE_SECONDS) -> None:
    """One request to the server's ``/health`` with a short timeout. Any HTTP answer counts as
    reachable (auth, proxies); a refused or silent port fails in seconds instead of after
    MLflow's minutes of retries."""
    try:
        with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout):
            return
    except urllib.error.HTTPError:
        return
    except (urllib.error.URLError, OSError, ValueError) as err:
        reason = getattr(err, "reason", err)
        raise ConfigError(f"tracking.uri: no MLflow server answers at {uri} ({reason})") from None


def check_artifacts(uri: str | None, artifacts: str | None) -> None:
    """With the embedded store the artifacts go to a local folder: it must be writable, or the
    upload fails at the very end of a finished run."""
    if uri and not uri.startswith("sqlite:"):
        return
    if artifacts and "://" in artifacts and not artifacts.startswith("file://"):
        return
    if artifacts:
        path = Path(artifacts.removeprefix("file://"))
    else:
        path = runs_root() / "artifacts"
    if path.exists() and not path.is_dir():
        raise ConfigError(f"tracking.artifacts: {path} is a file, not a folder")
    why = writable_target(path)
    if why:
        raise ConfigError(f"tracking.artifacts: cannot write artifacts to {path} ({why})")


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def warn_threads(threads: int) -> None:
    n = cores()
    if threads > n:
        print(f"dpnlab: warning: threads={threads} is more than the {n} CPU cores this process may use "
              "(oversubscribed threads slow training down)", file=sys.stderr)
