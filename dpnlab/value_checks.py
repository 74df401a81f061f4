"""The value checks that need only the config (no env built, no store opened): seed ranges,
algo names against what runs, task keys against the env's constructor, the store URI, an
OpenGL backend that cannot render, a budget a preset lacks, the keys a branch keeps, and the
``key=value`` arguments of the commands that are no Hydra job.

Apart from :mod:`dpnlab.config` (which calls them from ``validate``) so that the typed view and
its defaults read on one page; like it, nothing here loads torch, MLflow or pandas.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Sequence
from importlib.resources import files
from typing import Any

import dpnlab_tasks  # noqa: F401  (registers the gymnasium ids check_task_kwargs looks up)
import gymnasium as gym

from dpnlab.errors import ConfigError


def check_budget(choices: dict[str, Any], given: list[str] | tuple[str, ...] = ()) -> None:
    """``budget=<b>`` other than ``paper`` needs the preset's own ``conf/budget/<preset>/<b>.yaml``
    (its defaults list names it): a preset without one would silently run at the paper's budget.
    And an alias that fixes its preset's budget (``experiment=fig6_eta_cpu`` is
    ``experiment=fig6_eta budget=cpu``) refuses a ``budget=`` that contradicts it, which would
    otherwise be ignored. ``choices`` is Hydra's ``hydra.runtime.choices``; ``given`` the
    command line's overrides (``hydra.overrides.task``)."""
    budget = choices.get("budget") or "paper"
    asked = [o.split("=", 1)[1] for o in given if o.split("=", 1)[0].lstrip("+") == "budget" and "=" in o]
    fixed = {k: v for k, v in choices.items() if k.startswith("budget/") and v not in (None, budget)}
    if asked and fixed:
        preset = choices.get("experiment")
        base = next(iter(fixed)).split("/", 1)[1].split("@", 1)[0]
        raise ConfigError(f"budget: experiment={preset} is experiment={base} budget={next(iter(fixed.values()))} "
                          f"(an alias): budget={asked[-1]} contradicts it; give experiment={base} budget={asked[-1]}")
    if budget == "paper" or any(k.startswith("budget/") and v == budget for k, v in choices.items()):
        return
    preset = choices.get("experiment")
    if preset is None:
        raise ConfigError(f"budget: budget={budget} scales a preset: give experiment=<preset> "
                          "(presets with a cpu budget: conf/budget/<preset>/)")
    twin = files("dpnlab_conf").joinpath("experiment", f"{preset}_{budget}.yaml")
    hint = f"; its own {budget}-sized preset is experiment={preset}_{budget}" if twin.is_file() else ""
    raise ConfigError(f"budget: experiment={preset} has no {budget} budget (conf/budget/<preset>/{budget}.yaml "
                      f"exists for: {', '.join(_budget_presets(budget)) or 'none'}){hint}")


def _budget_presets(budget: str) -> list[str]:
    root = files("dpnlab_conf").joinpath("budget")
    return sorted(p.name for p in root.iterdir() if p.is_dir() and p.joinpath(f"{budget}.yaml").is_file())


SEED_MAX = 2**32 - 1          # numpy's legacy seeding and gymnasium's reset seeds stop here
# algo.family → (name without dueling, name with dueling); None: no dueling variant exists
NAMES: dict[str, tuple[str, str | None]] = {"dpn": ("dpn", "ddpn"), "dqn": ("dqn", "dueling_dqn"),
                                            "supervised": ("supervised", None), "random": ("random", None)}
SCHEMES = {"sqlite", "http", "https", "file", "postgresql", "mysql", "mssql", "databricks"}


# ---------------------------------------------------------------------------------- contradictions
def check_values(c: Any) -> None:
    """Contradictions and ranges that need only the config (``c``: a :class:`dpnlab.config.Config`;
    typed loosely, as this module sits below the one that defines it)."""
    if not 0 <= c.seed <= SEED_MAX:
        raise ConfigError(f"seed: must be in [0, 2**32 - 1], got {c.seed}")
    if c.seeds is not None:
        check_seeds(list(c.seeds))
    check_algo_name(c.algo.name, c.algo.family, c.algo.dueling, c.learn.update_every)
    if c.init.demo_file and c.init.name != "demo":
        raise ConfigError(f"init.demo_file: given ({c.init.demo_file}) but init={c.init.name}: "
                          "add init=demo to learn from it")
    uri = c.tracking.uri
    if uri:
        scheme = uri.split("://", 1)[0].split("+", 1)[0].lower() if "://" in uri else ""
        if scheme not in SCHEMES:
            raise ConfigError(f"tracking.uri: {uri!r} is not a store MLflow can open "
                              "(sqlite:///<abs path>, http(s)://host:port, postgresql://...)")
        if scheme == "sqlite" and uri.removeprefix("sqlite://").strip("/").split("?")[0] in ("", ":memory:"):
            raise ConfigError(f"tracking.uri: {uri} keeps the run in memory and loses it at exit: "
                              "use a file, sqlite:///<abs path>")


def check_seeds(seeds: list[int]) -> None:
    """``seeds=[...]``: a non-empty list of distinct seeds in numpy's range (each is a run of its own)."""
    if not seeds:
        raise ConfigError("seeds: an empty list: give at least one seed (or leave seeds unset and use seed=)")
    bad = [s for s in seeds if not 0 <= s <= SEED_MAX]
    if bad:
        raise ConfigError(f"seeds: must be in [0, 2**32 - 1], got {bad[0]}")
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise ConfigError(f"seeds: seed {dup[0]} appears twice (each seed is one run)")


def check_algo_name(name: str, family: str, dueling: bool, update_every: str) -> None:
    """A run is filed under ``algo.name``: for the built-in families it must be what runs.

    The name is ``family`` + ``dueling`` (``dpn``/``ddpn``, ``dqn``/``dueling_dqn``, ...), or that
    with the schedule it claims (``dqn_episode``: then ``learn.update_every`` must be episode).
    We reject rather than derive: ``algo.name=x`` and ``algo=dqn algo.dueling=true`` are both
    a user's stated intent that contradicts the rest, and a silently rewritten name is as
    misleading as a wrong one. Families from outside dpnlab (a module on ``hydra.searchpath``)
    name themselves."""
    if family not in NAMES:
        return
    plain, duel = NAMES[family]
    if dueling and duel is None:
        raise ConfigError(f"algo.dueling: algo.family={family} has no dueling variant, got true")
    expected = duel if dueling else plain
    if name in (expected, f"{expected}_{update_every}"):
        return
    base, _, schedule = name.rpartition("_")
    if base == expected and schedule in ("step", "episode", "iteration"):
        raise ConfigError(f"algo.name: {name!r} names the {schedule} schedule but learn.update_every={update_every}")
    raise ConfigError(f"algo.name: {name!r} is not what runs: algo.family={family} with "
                      f"algo.dueling={str(dueling).lower()} is {expected} (use algo={expected})")


def check_task_kwargs(task: Any) -> None:
    """Unknown task keys are caught against the env constructor's signature (no env is built);
    ``task``: a :class:`dpnlab.config.TaskConfig`."""
    try:
        spec = gym.spec(task.env_id)
    except gym.error.Error:
        raise ConfigError(f"task.env_id: unknown gymnasium id {task.env_id!r}") from None
    entry = spec.entry_point
    if isinstance(entry, str):
        module, _, attr = entry.partition(":")
        try:   # a cloth task's module imports mujoco, which reads MUJOCO_GL as it loads
            entry = getattr(__import__(module, fromlist=[attr]), attr)
        except Exception as err:
            raise gl_error(err, task.name) or ConfigError(
                f"task.env_id: {task.env_id} cannot be loaded ({type(err).__name__}: {err})".splitlines()[0]) from None
    params = inspect.signature(entry.__init__).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    known = [n for n in params if n not in ("self", "render_mode")]
    for key in task.kwargs:
        if key not in known:
            raise ConfigError(f"task.{key}: not a parameter of {task.env_id} (known: {', '.join(known)})")


def gl_error(err: BaseException, task: str) -> ConfigError | None:
    """The one line for an OpenGL backend (``MUJOCO_GL``) that cannot render ``task`` here: a
    value MuJoCo does not know fails as mujoco loads, one without a display (glfw on a server)
    at the first frame. None when ``err`` is about something else."""
    text = f"{type(err).__name__}: {err}"
    if "MUJOCO_GL" not in text and "GLBackendError" not in text:
        return None
    reason = str(err).split("; install", 1)[0].strip().splitlines()[0]
    return ConfigError(f"MUJOCO_GL: {os.environ.get('MUJOCO_GL', '')!r} cannot render task={task} here ({reason}); "
                       "use MUJOCO_GL=egl or osmesa, or leave it unset for dpnlab to choose")


#: what a branch (``branch=``, dpnlab.jobs.branch) keeps from its checkpoint whatever the command line says
_SHAPE = "it shapes the checkpoint's memory D, its minibatches or its iterations"
BRANCH_FIXED = {"learn.memory": _SHAPE, "learn.batch_size": _SHAPE, "learn.steps": _SHAPE, "learn.episodes": _SHAPE,
                "learn.optimizer": "the checkpoint's optimiser state is its optimiser's (change learn.lr instead)",
                "eta": "η is what P means (π ∝ exp(η·P))",
                "seeds": "a branch is one run, from one seed's checkpoint",
                "resume": "resume continues a run, branch starts a new one from a checkpoint: give one of them",
                **{g: "the config is the checkpoint's: give the keys to change one by one"
                   for g in ("algo", "task", "init", "line", "experiment", "ablation", "budget", "hparams_search",
                             "debug")}}


def check_branch_keys(keys: Sequence[str]) -> None:
    """With ``branch=`` among the command line's ``keys``: one of :data:`BRANCH_FIXED` is an error."""
    for key in keys:
        if key in BRANCH_FIXED:
            raise ConfigError(f"{key}: cannot be given with branch=: {BRANCH_FIXED[key]}")


def key_values(argv: Sequence[str], known: Sequence[str], command: str,
               error: type[Exception] = ConfigError) -> list[tuple[str, str]]:
    """The ``key=value`` arguments of a command that is no Hydra job (``report``, ``claims``,
    ``rollout``, ``gradcam``), in order. Values are taken verbatim: an MLflow filter string is
    full of quotes and ``=``, which Hydra's override grammar would try to parse. A malformed
    item or a key not in ``known`` is one ``error`` line naming it."""
    pairs = []
    for item in argv:
        key, eq, value = item.partition("=")
        if not eq:
            raise error(f"{item!r}: expected key=value (keys: {', '.join(known)})")
        if key not in known:
            raise error(f"{key}: unknown key for dpnlab {command} (known: {', '.join(known)})")
        pairs.append((key, value))
    return pairs
