"""``resume=``: the checkpoint a run continues from and the config it continues with.

The lookup (MLflow run id, run dir, checkpoint file) and the config rebuilt from the
checkpoint are :mod:`dpnlab.store.lookup`' (``dpnlab rollout`` uses the same); here is what a resume
adds: which keys may change, and a command line that contradicts the checkpoint is an error.
A group's resume (``resume=<group dir>``) is :func:`dpnlab.jobs.group_job.resolve_group_resume`,
one :func:`resolve_resume` per seed. A run stopped between the making of its MLflow run and its
first checkpoint resumes from its start (:func:`dpnlab.store.lookup.read_state`), in that MLflow run.
"""

from __future__ import annotations

from pathlib import Path

from dpnlab.config import Config, to_flat_params
from dpnlab.errors import ConfigError
from dpnlab.preflight import probe_server
from dpnlab.store import lookup
from dpnlab.store.tracking import default_uri

# may change on resume; the rest is the checkpoint's
RESUMABLE = {"resume", "iterations", "device", "threads", "flush_denormal", "learn.stack", "learn.parallel_seeds",
             "keep_checkpoints"}


def resolve_resume(cfg: Config, explicit: list[str], group: bool = False) -> tuple[Config, dict]:
    """The checkpoint named by ``resume`` (a run dir, a checkpoint file or an MLflow run id) and
    the config to continue with: the checkpoint's own, except for :data:`RESUMABLE` keys.
    A key given on the command line that contradicts the checkpoint is an error (``seeds``, and
    with ``group`` ``seed``, are the group's: :func:`resolve_group_resume`)."""
    state = lookup.read_state(lookup.locate(str(cfg.resume), cfg.tracking.uri))
    old = lookup.saved_config(state)
    now_flat, old_flat = to_flat_params(cfg), to_flat_params(old)
    if not group and cfg.seeds and any(item.lstrip("+~").split("=", 1)[0] == "seeds" for item in explicit):
        raise ConfigError(f"resume: seeds={list(cfg.seeds)} contradicts the checkpoint, one run of seed={old.seed} "
                          f"({state['path']}): a resumed run keeps its own seed; drop seeds")
    for item in explicit:
        key = item.lstrip("+~").split("=", 1)[0]
        if key in RESUMABLE or key.startswith("hydra") or key in ("experiment", "seeds") or (group and key == "seed"):
            continue   # seeds (and a group's seed) are the group's, not one seed's
        flat_key = f"{key}.name" if key in ("algo", "task", "init") else key
        if now_flat.get(flat_key) != old_flat.get(flat_key):
            raise ConfigError(f"resume: {key}={now_flat.get(flat_key)} contradicts the checkpoint's "
                              f"{key}={old_flat.get(flat_key)} ({state['path']})")
    if any(item.split("=", 1)[0] == "experiment" for item in explicit):
        preset = [item for item in explicit if item.split("=", 1)[0] == "experiment"][-1]   # the last one wins
        # not computed (and a resumed branch keeps its branch=)
        free = RESUMABLE | {"demo", "report", "note", "seeds", "branch"} | ({"seed"} if group else set())
        for key, value in now_flat.items():
            if key.split(".")[0] in free or key in free or key in ("tracking.uri", "tracking.artifacts"):
                continue
            if value != old_flat.get(key, value):
                raise ConfigError(f"resume: {preset} contradicts the checkpoint ({key}={value}, the checkpoint's "
                                  f"{old_flat.get(key)}): a resumed run keeps its own config; drop {preset}")
    if not old.tracking.uri:   # a checkpoint from before the URI was recorded: the job's own file has it
        old.tracking.uri = lookup.job_uri(state) or old.tracking.uri
    _check_store(old.tracking.uri or default_uri(), state)
    given = {item.split("=", 1)[0] for item in explicit}
    for key in sorted((RESUMABLE - {"resume"}) & given):   # a checkpoint without a newer key has its default
        group, _, name = key.rpartition(".")
        setattr(getattr(old, group) if group else old, name, getattr(getattr(cfg, group) if group else cfg, name))
    old.resume = cfg.resume
    return old, state


def _check_store(uri: str, state: dict) -> None:
    """The run's store is where the checkpoint says and holds the run, before anything is made:
    a store that moved would otherwise be created anew, empty, where it was. A run stopped
    before its ``job.json`` had its id is looked up by its dir (``start`` states)."""
    if uri.startswith(("http://", "https://")):
        probe_server(uri)
    if state.get("start") and not state.get("run_id"):
        lookup.check_store(uri, None)
        state["run_id"] = lookup.find_run(uri, Path(state["path"]).parent)
        return
    lookup.check_store(uri, state.get("run_id"))
