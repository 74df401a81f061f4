"""Typed view of the composed Hydra config, and its validation.

Hydra composes ``conf/``; :func:`validate` checks the result against these dataclasses
(unknown keys, wrong types) and against the values that cannot work (η ≤ 0, E < minibatch,
negative counts, ...) *before any work starts*, so that a bad run never creates an MLflow
run or a checkpoint. Every problem becomes one :class:`ConfigError` line naming the key.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

TASK_META_KEYS = ("name", "env_id", "experiment")


def seed_tag(seed: Any, seeds: Any = None) -> str:
    """``s3`` for one seed, ``s0_1_2`` for a group (``s0-9x10`` for long ones): run dir names."""
    if not seeds:
        return f"s{seed}"
    seeds = list(seeds)
    return "s" + "_".join(map(str, seeds)) if len(seeds) <= 5 else f"s{seeds[0]}-{seeds[-1]}x{len(seeds)}"


OmegaConf.register_new_resolver("seed_tag", seed_tag, replace=True)   # conf/config.yaml: hydra.run.dir


class ConfigError(ValueError):
    """A user-facing, one-line configuration problem (the CLI exits with code 2)."""


@dataclass
class LearnConfig:
    episodes: int = 5
    steps: int = 30
    memory: int = 450
    target_updates: int = 2
    epochs: int = 80
    demo_samples: int = 300
    init_updates: int = 20
    batch_size: int = 32
    gamma: float = 0.99
    lr: float = 1e-4
    optimizer: str = "adam"
    loss_threshold: float = 0.0
    update_every: str = "episode"
    eval_episodes: int = 1
    diverge_above: float = 1.0e6
    precision: str = "fp32"   # fp32 | bf16 | auto: the network passes of the updates (dpnlab.precision)
    stack: str = "auto"       # auto | off | vmap | grouped: a group's updates stacked or seed by seed


@dataclass
class AlgoConfig:
    name: str = "ddpn"
    family: str = "dpn"
    dueling: bool = False
    operator: str = "lse"
    loss: str = "mse"
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_fraction: float = 0.5
    target_every: Optional[int] = None   # None: one iteration of samples, M·T (resolved by validate)
    replay: int = 100000


@dataclass
class TaskConfig:
    name: str = "reacher"
    env_id: str = "dpnlab/Reacher-v0"
    experiment: str = "reacher"
    kwargs: dict = field(default_factory=dict)  # the yaml's other task keys, passed to the env


@dataclass
class InitConfig:
    name: str = "none"
    demo_file: Optional[str] = None


@dataclass
class TrackingConfig:
    uri: Optional[str] = None
    experiment: Optional[str] = None
    artifacts: Optional[str] = None
    checkpoint: bool = True


@dataclass
class DemoConfig:
    """Options of ``dpnlab demo`` (ignored by train)."""
    mode: str = "scripted"        # scripted | human
    out: Optional[str] = None     # default runs/demos/<task>-<L>.npz


@dataclass
class ReportConfig:
    """Options of ``dpnlab report`` (ignored by train): which runs, where the files go.

    The selections are ANDed; none at all selects every run outside the ``reports`` experiment.
    """
    experiment: Optional[list[str]] = None   # MLflow experiment names
    sweep: Optional[str] = None               # tag sweep_id, or the sweep's parent run id
    filter: Optional[str] = None              # an MLflow search filter string
    out: Optional[str] = None                 # default runs/reports/<timestamp>/
    threshold: Optional[float] = None         # train/avg_reward level for samples_to_threshold
    by: Optional[list[str]] = None            # more group keys: params (learn.gamma, task.zero_pose) or note


@dataclass
class Config:
    seed: int = 0
    seeds: Optional[list[int]] = None   # train these seeds together in one process (dpnlab.group)
    eta: float = 1.0
    iterations: int = 16
    device: str = "auto"
    threads: int = 2
    resume: Optional[str] = None
    note: Optional[str] = None   # free text logged as a param: what a preset scales down (shown on report figures)
    learn: LearnConfig = field(default_factory=LearnConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    init: InitConfig = field(default_factory=InitConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    report: ReportConfig = field(default_factory=ReportConfig)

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
    _check(L.loss_threshold >= 0, "learn.loss_threshold", "must be >= 0 (0 = off)", L.loss_threshold)
    _check(L.optimizer in ("adam", "rmsprop"), "learn.optimizer", "must be adam or rmsprop", L.optimizer)
    _check(L.update_every in ("step", "episode", "iteration"), "learn.update_every",
           "must be step, episode or iteration", L.update_every)
    _check(L.precision in ("fp32", "bf16", "auto"), "learn.precision", "must be fp32, bf16 or auto", L.precision)
    _check(L.stack in ("auto", "off", "vmap", "grouped"), "learn.stack", "must be auto, off, vmap or grouped", L.stack)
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
    _check(c.demo.mode in ("scripted", "human"), "demo.mode", "must be scripted or human", c.demo.mode)
    _check(c.device == "auto" or c.device.split(":")[0] in ("cpu", "cuda", "mps"), "device",
           "must be auto, cpu, cuda, cuda:N or mps", c.device)
    check_task_kwargs(c.task)
    from dpnlab.preflight_checks import check_values  # contradictions between keys, seed range, store URI
    check_values(c)
    return c


def check_task_kwargs(task: TaskConfig) -> None:
    """Unknown task keys are caught against the env constructor's signature (no env is built)."""
    import dpnlab_tasks  # noqa: F401  (registers the ids)
    import gymnasium as gym

    try:
        spec = gym.spec(task.env_id)
    except gym.error.Error:
        raise ConfigError(f"task.env_id: unknown gymnasium id {task.env_id!r}") from None
    entry = spec.entry_point
    if isinstance(entry, str):
        module, _, attr = entry.partition(":")
        entry = getattr(__import__(module, fromlist=[attr]), attr)
    params = inspect.signature(entry.__init__).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    known = [n for n in params if n not in ("self", "render_mode")]
    for key in task.kwargs:
        if key not in known:
            raise ConfigError(f"task.{key}: not a parameter of {task.env_id} (known: {', '.join(known)})")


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
        return validate(hydra_compose("config", overrides=list(overrides or [])))
