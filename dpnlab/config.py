"""Typed view of the composed Hydra config, and its validation.

Hydra composes ``conf/``; :func:`validate` checks the result against these dataclasses
(unknown keys, wrong types) and against the values that cannot work (η ≤ 0, E < minibatch,
negative counts, ...) *before any work starts*, so that a bad run never creates an MLflow
run or a checkpoint. Every problem becomes one :class:`ConfigError` line naming the key.

**Each default is stated once, in ``conf/``** (the yaml a user reads with ``--cfg job`` and
overrides): ``conf/config.yaml`` and ``conf/tracking/store.yaml`` for training, the task file for
the paper's budget (η, I, M, T, E, N, U, L, K), the algo file for ``learn.update_every``,
``conf/report.yaml`` and ``conf/demo.yaml`` for those commands. The dataclasses below hold the
types, and take their defaults from those files (:data:`_D`): they are what a checkpoint older
than a key gets, and ``Config()``. A default written here as a literal would be a second copy
that drifts (``tests/test_config_defaults.py`` fails on one). Only keys no yaml states (the
DQN's ε schedule and replay for a DPN run, ``task.kwargs``, ``init.demo_file`` of none) are the
dataclasses' own; a yaml that states one of them must state the same value.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from importlib.resources import files
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from dpnlab.errors import ConfigError
from dpnlab.value_checks import check_budget, check_task_kwargs, check_values

TASK_META_KEYS = ("name", "env_id", "experiment")
#: sections a checkpoint's config held when train's config carried the other commands' keys
LEGACY_SECTIONS = ("demo", "report")


def _yaml(*parts: str) -> DictConfig:
    node = OmegaConf.create(files("dpnlab_conf").joinpath(*parts).read_text())
    return OmegaConf.masked_copy(node, [k for k in node if k not in ("defaults", "hydra")])


#: the defaults as ``conf/`` states them for a plain ``dpnlab train`` (algo ddpn = dpn + dueling,
#: task reacher, init none): the one source of the dataclasses' defaults below
_D = OmegaConf.merge(_yaml("config.yaml"), {"tracking": _yaml("tracking", "store.yaml")},
                     {"algo": _yaml("algo", "dqn.yaml").algo},   # ε schedule, replay: the DQN family's
                     _yaml("algo", "dpn.yaml"), _yaml("algo", "ddpn.yaml"), _yaml("task", "reacher.yaml"),
                     {"init": _yaml("init", "none.yaml")}, _yaml("report.yaml"), _yaml("demo.yaml"))


def _d(key: str, default: Any = None) -> Any:
    """``conf/``'s default of ``key`` (``learn.epochs``); ``default`` only for keys no yaml states."""
    value = OmegaConf.select(_D, key, default=default)
    return value if not isinstance(value, DictConfig) else OmegaConf.to_container(value)


def seed_tag(seed: Any, seeds: Any = None) -> str:
    """``s3`` for one seed, ``s0_1_2`` for a group (``s0-9x10`` for long ones): run dir names."""
    if not seeds:
        return f"s{seed}"
    seeds = list(seeds)
    return "s" + "_".join(map(str, seeds)) if len(seeds) <= 5 else f"s{seeds[0]}-{seeds[-1]}x{len(seeds)}"


OmegaConf.register_new_resolver("seed_tag", seed_tag, replace=True)   # conf/config.yaml: hydra.run.dir
# ``${pid:}``: this process's id in the run and sweep dirs' names, so that two commands started in
# one directory within the same second never share a dir (the time names it to the second only).
# Cached in the config (as Hydra's ``${now:}``): a launcher's workers see the dir their parent named.
OmegaConf.register_new_resolver("pid", lambda: str(os.getpid()), use_cache=True, replace=True)


@dataclass
class LearnConfig:
    episodes: int = _d("learn.episodes")
    steps: int = _d("learn.steps")
    memory: int = _d("learn.memory")
    target_updates: int = _d("learn.target_updates")
    epochs: int = _d("learn.epochs")
    demo_samples: int = _d("learn.demo_samples")
    init_updates: int = _d("learn.init_updates")
    batch_size: int = _d("learn.batch_size")
    gamma: float = _d("learn.gamma")
    lr: float = _d("learn.lr")
    optimizer: str = _d("learn.optimizer")
    loss_threshold: float = _d("learn.loss_threshold")
    update_every: str = _d("learn.update_every")
    eval_episodes: int = _d("learn.eval_episodes")
    diverge_above: float = _d("learn.diverge_above")
    precision: str = _d("learn.precision")   # fp32 | bf16 | auto: the updates' network passes (dpnlab.seeds.precision)
    stack: str = _d("learn.stack")   # auto | off | vmap | grouped: a group's updates stacked or seed by seed
    parallel_seeds: str = _d("learn.parallel_seeds")   # auto | n >= 1: seeds updated at once, a torch thread each
    grad_clip: float = _d("learn.grad_clip")   # > 0: clip each step's total gradient norm to this (0 = off)
    drop_last: bool = _d("learn.drop_last")   # no gradient step on an epoch's short last minibatch (450 = 14·32 + 2)
    eval_set: int = _d("learn.eval_set")   # the task's fixed evaluation set's size (-1: learn.memory; 0: none)


@dataclass
class AlgoConfig:
    name: str = _d("algo.name")
    family: str = _d("algo.family")
    dueling: bool = _d("algo.dueling")
    operator: str = _d("algo.operator")
    loss: str = _d("algo.loss")
    epsilon_start: float = _d("algo.epsilon_start")
    epsilon_end: float = _d("algo.epsilon_end")
    epsilon_fraction: float = _d("algo.epsilon_fraction")
    target_every: Optional[int] = _d("algo.target_every")   # None: one iteration of samples, M·T (resolved by validate)
    replay: int = _d("algo.replay")


@dataclass
class TaskConfig:
    name: str = _d("task.name")
    env_id: str = _d("task.env_id")
    experiment: str = _d("task.experiment")
    kwargs: dict = field(default_factory=dict)  # the yaml's other task keys, passed to the env


@dataclass
class InitConfig:
    name: str = _d("init.name")
    demo_file: Optional[str] = _d("init.demo_file")


@dataclass
class TrackingConfig:
    uri: Optional[str] = _d("tracking.uri")
    experiment: Optional[str] = _d("tracking.experiment")
    artifacts: Optional[str] = _d("tracking.artifacts")
    checkpoint: bool = _d("tracking.checkpoint")


@dataclass
class DemoConfig:
    """Options of ``dpnlab demo`` (``conf/demo.yaml``; :func:`validate_demo`)."""
    mode: str = _d("demo.mode")   # scripted | human
    out: Optional[str] = _d("demo.out")   # default runs/demos/<task>-<L>.npz


@dataclass
class ReportConfig:
    """Options of ``dpnlab report`` (``conf/report.yaml``): which runs, where the files go.

    The selections are ANDed; none at all selects every run outside the ``reports`` experiment.
    """
    experiment: Optional[list[str]] = _d("report.experiment")   # MLflow experiment names
    sweep: Optional[str] = _d("report.sweep")   # tag sweep_id, or the sweep's parent run id
    filter: Optional[str] = _d("report.filter")   # an MLflow search filter string
    out: Optional[str] = _d("report.out")   # default runs/reports/<timestamp>/
    threshold: Optional[float] = _d("report.threshold")   # train/avg_reward level for samples_to_threshold
    by: Optional[list[str]] = _d("report.by")   # more group keys: params (learn.gamma, task.zero_pose) or note


@dataclass
class Config:
    seed: int = _d("seed")
    seeds: Optional[list[int]] = _d("seeds")   # train these seeds together in one process (dpnlab.seeds.group)
    eta: float = _d("eta")
    iterations: int = _d("iterations")
    device: str = _d("device")
    threads: int = _d("threads")
    flush_denormal: bool = _d("flush_denormal")   # FTZ/DAZ on the CPU (dpnlab.seeds.precision.cpu_float_mode)
    resume: Optional[str] = _d("resume")
    branch: Optional[str] = _d("branch")   # a checkpoint to start a new run from (dpnlab.jobs.branch)
    keep_checkpoints: bool = _d("keep_checkpoints")   # keep checkpoint-<i>.pt beside checkpoint.pt after each iteration
    note: Optional[str] = _d("note")   # free text logged as a param: what a preset scales down (on report figures)
    learn: LearnConfig = field(default_factory=LearnConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    init: InitConfig = field(default_factory=InitConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    @property
    def total_steps(self) -> int:
        """The run's sample budget I·M·T (demonstrations not counted)."""
        return self.iterations * self.learn.episodes * self.learn.steps


def _omegaconf_line(err: OmegaConfBaseException) -> str:
    key = getattr(err, "full_key", None) or "config"
    msg = str(getattr(err, "msg", err)).splitlines()[0]
    return f"{key}: {msg}"


def _check(cond: bool, key: str, msg: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"{key}: {msg}, got {value!r}")


def validate(cfg: DictConfig | dict) -> Config:
    """Composed config → :class:`Config`, or :class:`ConfigError` with one line naming the key."""
    try:   # resolving runs the interpolations: an unset ${oc.env:...} fails here, as one line
        raw = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    except OmegaConfBaseException as err:
        raise ConfigError(_omegaconf_line(err)) from None
    raw.pop("hydra", None)
    if not isinstance(cfg, DictConfig):   # a checkpoint's config from when train's held them (ignored)
        for section in LEGACY_SECTIONS:
            raw.pop(section, None)
    task = dict(raw.get("task") or {})
    raw["task"] = {k: task.pop(k) for k in TASK_META_KEYS if k in task} | {"kwargs": task}
    try:
        merged = OmegaConf.merge(OmegaConf.structured(Config), raw)
        c: Config = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        raise ConfigError(_omegaconf_line(err)) from None

    L = c.learn
    _check(math.isfinite(c.eta) and c.eta > 0, "eta", "must be a finite number > 0", c.eta)
    _check(c.iterations >= 1, "iterations", "must be >= 1", c.iterations)
    # `resume=$DIR` with DIR unset: a fresh run at the full budget would start silently
    _check(c.resume is None or bool(str(c.resume).strip()), "resume",
           "must name a run (its dir, its checkpoint or its MLflow run id), not be empty (an unset shell variable?)",
           c.resume)
    _check(c.branch is None or bool(str(c.branch).strip()), "branch",
           "must name a checkpoint (a file, a run dir or an MLflow run id), not be empty (an unset shell variable?)",
           c.branch)
    _check(c.threads >= 1, "threads", "must be >= 1", c.threads)
    for key in ("episodes", "steps", "memory", "target_updates", "epochs", "batch_size", "eval_episodes"):
        _check(getattr(L, key) >= 1, f"learn.{key}", "must be >= 1", getattr(L, key))
    for key in ("demo_samples", "init_updates"):
        _check(getattr(L, key) >= 0, f"learn.{key}", "must be >= 0", getattr(L, key))
    _check(L.memory >= L.batch_size, "learn.memory",
           f"must be at least one minibatch (learn.batch_size={L.batch_size})", L.memory)
    _check(0.0 <= L.gamma < 1.0, "learn.gamma", "must be in [0, 1)", L.gamma)
    _check(math.isfinite(L.lr) and L.lr > 0, "learn.lr", "must be a finite number > 0", L.lr)
    _check(L.diverge_above > 0, "learn.diverge_above", "must be > 0", L.diverge_above)
    # inf would end every sub-problem after its first epoch: a finite level or 0
    _check(math.isfinite(L.loss_threshold) and L.loss_threshold >= 0, "learn.loss_threshold",
           "must be a finite number >= 0 (0 = off)", L.loss_threshold)
    _check(math.isfinite(L.grad_clip) and L.grad_clip >= 0, "learn.grad_clip", "must be a finite number >= 0 (0 = off)",
           L.grad_clip)
    _check(L.eval_set >= -1, "learn.eval_set", "must be >= 0, or -1 for learn.memory", L.eval_set)
    if L.eval_set == -1:
        L.eval_set = L.memory
    _check(L.optimizer in ("adam", "rmsprop"), "learn.optimizer", "must be adam or rmsprop", L.optimizer)
    _check(L.update_every in ("step", "episode", "iteration"), "learn.update_every",
           "must be step, episode or iteration", L.update_every)
    _check(L.precision in ("fp32", "bf16", "auto"), "learn.precision", "must be fp32, bf16 or auto", L.precision)
    _check(L.stack in ("auto", "off", "vmap", "grouped"), "learn.stack", "must be auto, off, vmap or grouped", L.stack)
    L.parallel_seeds = str(L.parallel_seeds)
    _check(L.parallel_seeds == "auto" or (L.parallel_seeds.isdigit() and int(L.parallel_seeds) >= 1),
           "learn.parallel_seeds", "must be auto or an integer >= 1", L.parallel_seeds)
    A = c.algo
    _check(A.operator in ("lse", "boltzmann"), "algo.operator", "must be lse or boltzmann", A.operator)
    _check(A.loss in ("mse", "huber"), "algo.loss", "must be mse or huber", A.loss)
    _check(0.0 <= A.epsilon_end <= A.epsilon_start <= 1.0, "algo.epsilon_start",
           "need 0 <= algo.epsilon_end <= algo.epsilon_start <= 1", (A.epsilon_start, A.epsilon_end))
    _check(A.epsilon_fraction > 0, "algo.epsilon_fraction", "must be > 0", A.epsilon_fraction)
    if A.target_every is None:   # "one iteration of samples": 150 reacher/handkerchief, 40 t-shirt
        A.target_every = L.episodes * L.steps
    _check(A.target_every >= 1, "algo.target_every", "must be >= 1", A.target_every)
    _check(A.replay >= L.batch_size, "algo.replay", "must be at least one minibatch", A.replay)
    if L.update_every == "step":
        _check(A.family in ("dqn",), "learn.update_every",
               f"'step' is the DQN schedule; algo={A.name} learns per episode or iteration", L.update_every)
        _check(A.target_every <= c.total_steps, "algo.target_every",
               f"the run's {c.total_steps} samples (iterations x learn.episodes x learn.steps) give no "
               f"target copy at all (θ⁻ would stay the initial net): use at most {c.total_steps}", A.target_every)
    _check(c.init.name in ("none", "demo"), "init", "must be none or demo", c.init.name)
    if c.init.name == "demo":
        _check(L.demo_samples >= 1, "learn.demo_samples", "must be >= 1 with init=demo", L.demo_samples)
    if A.family == "supervised":
        _check(c.init.name == "demo", "init", "algo=supervised learns from demonstrations: use init=demo",
               c.init.name)
    _check(c.device == "auto" or c.device.split(":")[0] in ("cpu", "cuda", "mps"), "device",
           "must be auto, cpu, cuda, cuda:N or mps", c.device)
    check_task_kwargs(c.task)
    check_values(c)   # contradictions between keys, seed range, store URI
    return c


def validate_demo(cfg: DictConfig) -> tuple[Config, DemoConfig]:
    """``dpnlab demo``'s composed config (``conf/demo.yaml``: the training config and ``demo.*``)."""
    demo = cfg.get("demo") or {}
    try:
        d: DemoConfig = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(DemoConfig), demo))
    except OmegaConfBaseException as err:
        raise ConfigError("demo." + _omegaconf_line(err)) from None
    _check(d.mode in ("scripted", "human"), "demo.mode", "must be scripted or human", d.mode)
    train = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "demo"])
    return validate(train), d


def to_flat_params(cfg: Config) -> dict[str, str]:
    """The resolved config flattened to MLflow params ``a.b.c -> str``."""
    out: dict[str, str] = {}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            out[prefix] = str(node)

    d = OmegaConf.to_container(OmegaConf.structured(cfg))
    task = d["task"]
    d["task"] = {k: task[k] for k in TASK_META_KEYS} | task["kwargs"]
    walk("", d)
    return out


def compose(overrides: list[str] | None = None) -> Config:
    """Compose ``conf/`` with Hydra's Compose API and validate: for tests, benches, notebooks.

    (No multirun, launchers or output dirs here: the CLI uses ``@hydra.main`` for those.)
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="dpnlab_conf", version_base=None):
        cfg = hydra_compose("config", overrides=list(overrides or []), return_hydra_config=True)
    check_budget(OmegaConf.to_container(cfg.hydra.runtime.choices),
                 OmegaConf.to_container(cfg.hydra.overrides.task))   # unresolved: ${hydra:...} lines
    with open_dict(cfg):
        del cfg["hydra"]
    return validate(cfg)
