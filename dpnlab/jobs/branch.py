"""``branch=``: a NEW run that starts from a checkpoint with a few learning keys changed.

The branch table of docs/runaway.md asks what one change does from the same state: a
checkpoint saved before a run ran away (``keep_checkpoints=true`` keeps one per iteration),
then one run per variant. A branch takes the checkpoint's agent, memory and loop counters and
the checkpoint's config; the command line may change only what says how learning goes on
(:func:`allowed`). Everything else is the source's, and a command line that contradicts it is
one line naming the key, before any run or dir is made. Its own MLflow run is tagged with the
source (:data:`BRANCH_OF`, :data:`BRANCH_ITERATION`) and continues the source's sample counter
(the metrics' step) and target-update counter (the ``update/`` diagnostics' step), so its
curves lie on the source's axes.
"""

from __future__ import annotations

from pathlib import Path

from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from dpnlab.config import TASK_META_KEYS, Config, to_flat_params, validate
from dpnlab.errors import ConfigError
from dpnlab.store import lookup
from dpnlab.store.tracking import default_uri
from dpnlab.value_checks import BRANCH_FIXED

BRANCH_OF = "dpnlab.branch_of"                # the source's MLflow run id
BRANCH_ITERATION = "dpnlab.branch_iteration"  # the source's completed iterations at the checkpoint
BRANCH_SAMPLES = "dpnlab.branch_samples"      # the source's sample counter there (the first metric step is after it)
BRANCH_SOURCE = "dpnlab.branch_source"        # the checkpoint file
KIND = "branch"                               # tag dpnlab.kind: no seed of a report's line

#: keys that change where and how long a branch runs, or its loss and target operator
FREE = ("iterations", "algo.loss", "algo.operator", "threads", "device", "flush_denormal", "note",
        "keep_checkpoints")


def allowed(key: str) -> bool:
    """May a branch change ``key``? The learning keys (``learn.*`` but the shapes and the
    optimiser's kind: :data:`dpnlab.value_checks.BRANCH_FIXED`, refused as the command line is
    parsed), the target operator and the loss, the budget, where it runs and is logged."""
    return key not in BRANCH_FIXED and (key in FREE or key.startswith(("learn.", "tracking.")))


def resolve_branch(cfg: Config, explicit: list[str]) -> tuple[Config, dict]:
    """The checkpoint ``cfg.branch`` names and the config the branch runs with: the checkpoint's,
    with the command line's :func:`allowed` keys applied. Returns ``(config, state)``; ``state``
    is the checkpoint with ``branch_tags`` (the new run's tags) added. Raises one
    :class:`ConfigError` line for anything else that differs from the checkpoint."""
    for key, given in (("resume", cfg.resume), ("seeds", cfg.seeds)):   # composed in, not on the command line
        if given:
            raise ConfigError(f"{key}: cannot be given with branch=: {BRANCH_FIXED[key]}")
    try:
        old, state = lookup.load(str(cfg.branch), cfg.tracking.uri)
    except ConfigError as err:   # runs' messages name the key `resume`: here it is `branch`
        raise ConfigError("branch:" + str(err).removeprefix("resume:")) from None
    where = state["path"]
    parsed = OverridesParser.create().parse_overrides(explicit)
    leaves = {o.key_or_group.lstrip("+~"): o for o in parsed}
    leaves = {k: o for k, o in leaves.items() if k != "branch" and not k.startswith(("hydra", "hydra/"))}
    now_flat, old_flat = to_flat_params(cfg), to_flat_params(old)
    for key in sorted(leaves):
        if key in BRANCH_FIXED:   # the command line's parse refuses these (dpnlab.cli.check_overrides)
            raise ConfigError(f"{key}: cannot be given with branch=: {BRANCH_FIXED[key]}")
        if not allowed(key) and now_flat.get(key) != old_flat.get(key):
            raise ConfigError(f"branch: {key}={now_flat.get(key)} differs from the checkpoint's "
                              f"{key}={old_flat.get(key)} ({where}): a branch changes only iterations, learn.* "
                              "(but its shapes and optimizer), algo.loss, algo.operator, threads, device, "
                              "tracking.*, note")
    new = _apply(old, {k: o.value() for k, o in leaves.items() if allowed(k)}, where)
    new.branch = cfg.branch
    done = int(state["loop"]["iteration"])
    if new.iterations <= done:
        raise ConfigError(f"branch: iterations={new.iterations} but the checkpoint ({where}) has completed {done} "
                          f"iteration{'s' if done != 1 else ''}: give iterations={done + 1} (one more) or more")
    if not state.get("run_id"):
        raise ConfigError(f"branch: checkpoint {where} names no MLflow run (its source)")
    if "tracking.uri" not in leaves:   # the source's store: it must hold the source
        new.tracking.uri = new.tracking.uri or default_uri()
        lookup.check_store(new.tracking.uri, state["run_id"], key="branch")
    state["branch_tags"] = {BRANCH_OF: state["run_id"], BRANCH_ITERATION: str(done),
                            BRANCH_SAMPLES: str(int(state["loop"]["samples"])),
                            BRANCH_SOURCE: str(Path(where).resolve()), "dpnlab.kind": KIND}
    for group in state["agent"]["optim"]["param_groups"]:   # torch restores the saved lr: the branch's wins
        group["lr"] = float(new.learn.lr)
    state["loop"]["history"] = []   # the source's iterations are the source run's (resume repairs from this)
    return new, state


def _apply(old: Config, values: dict, where: str) -> Config:
    """``old`` with ``values`` (dotted keys) set, validated as a new run's config is."""
    d = OmegaConf.to_container(OmegaConf.structured(old))
    task = d.pop("task")
    d["task"] = {k: task[k] for k in TASK_META_KEYS} | task["kwargs"]
    d["resume"], d["seeds"] = None, None
    conf = OmegaConf.create(d)
    for key, value in values.items():
        OmegaConf.update(conf, key, value, force_add=True)
    try:
        new = validate(conf)
    except ConfigError as err:
        raise ConfigError(f"branch: {err} (on the checkpoint's config, {where})") from None
    return new
