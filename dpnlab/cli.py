"""``dpnlab`` command line: parse the subcommand and dispatch; each command lives in its own module.

``train``/``sweep``/``demo`` are one ``@hydra.main`` app each (:mod:`dpnlab.commands.train`,
:mod:`dpnlab.commands.demo`); the console script picks the subcommand, rewrites ``sys.argv``
(``sweep`` adds ``--multirun``) and calls it, so Hydra's multirun, launchers (joblib, submitit)
and output dirs all work. Overrides are composed once up front (:func:`check_overrides`) so that an
error in the user's input is one line on stderr and exit code 2, raised before any MLflow run
exists. ``ui``, ``report``, ``rollout`` and ``gradcam`` are plain functions of ``argv``.
"""

from __future__ import annotations

import importlib
import itertools
import sys
from importlib.metadata import PackageNotFoundError, version

import hydra
from hydra import compose, initialize_config_module
from hydra._internal.utils import get_args_parser
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException, MissingConfigException
from omegaconf import ListConfig, OmegaConf, open_dict
from omegaconf.errors import InterpolationResolutionError, OmegaConfBaseException

from dpnlab.config import validate, validate_demo
from dpnlab.errors import ConfigError

# Only what parsing and validating the user's input needs (the config, the signal guard) is
# imported here. A command's own module (torch, MLflow, pandas under it) is imported by the
# dispatch below, once the input has passed: a bad value fails fast (`dpnlab train eta=-1`
# in about a second), before any of them loads. This is the one place dpnlab imports late.
from dpnlab.jobs.ending import deferred_signals, interrupted_line, signal_handlers
from dpnlab.value_checks import check_branch_keys, check_budget

USAGE = """usage: dpnlab <command> [hydra overrides...]

commands:
  train    one run            dpnlab train task=reacher algo=ddpn task.n_dof=15 seed=1
  sweep    Hydra multirun     dpnlab sweep eta=0.01,0.1,1 seed=0,1,2 algo=dpn,ddpn [hydra/launcher=joblib]
  demo     record demos       dpnlab demo task=handkerchief [mode=human] [out=FILE] [learn.demo_samples=300]
  report   figures + tables   dpnlab report report.experiment=reacher-5dof [report.sweep=ID] [report.out=DIR]
  claims   paper's claims     dpnlab claims [report.experiment=a,b] [report.out=DIR]   (claims.md + claims.csv)
  import   runs from files   dpnlab import docs/results/fig5_u80_5dof [tracking.uri=...]  (a report's runs.csv)
  results  rebuild results   dpnlab results [root=docs/results] [readme=README.md]   (make results)
  branches branch table      dpnlab branches <source run id | run dir> [out=DIR]   (runs of train branch=<ckpt>)
  rollout  greedy episode     dpnlab rollout run=<run id | run dir>      (frame strip PNG + GIF)
  gradcam  Grad-CAM maps      dpnlab gradcam run=<run id | run dir>
  ui       MLflow UI          dpnlab ui [--port 5000] [--uri sqlite:///...]

dpnlab --version: the installed version
options of the Hydra commands: --cfg job (print the config), --help (Hydra's help), -m/--multirun,
  -v (libraries' log lines on the terminal too; they always go to the job's log file)
"""

# commands that take their own key=value arguments: "module:function(argv) -> exit code"
PLAIN = {"report": "dpnlab.commands.report:main", "rollout": "dpnlab.commands.rollout:main",
         "gradcam": "dpnlab.commands.rollout:gradcam_main",
         "claims": "dpnlab.commands.claims:main", "import": "dpnlab.commands.import_runs:main",
         "results": "dpnlab.commands.results:main", "branches": "dpnlab.commands.branches:main"}



def _version() -> str:
    try:
        return version("dpnlab")
    except PackageNotFoundError:
        return "unknown (not installed)"


# ---------------------------------------------------------------------------------- dispatch
_CONF = "pkg://dpnlab_conf"
#: the Hydra commands' job functions, "module:function": imported once the overrides passed
HYDRA = {"train": "dpnlab.commands.train:train_entry", "sweep": "dpnlab.commands.train:train_entry",
         "demo": "dpnlab.commands.demo:demo_entry"}
#: each Hydra command's primary config in conf/ (demo's adds ``demo.*`` and its log dir to train's)
PRIMARY = {"train": "config", "sweep": "config", "demo": "demo"}


def _command(ref: str):
    """The function ``"module:function"`` names, its module imported now (see the imports above)."""
    module, func = ref.split(":")
    return getattr(importlib.import_module(module), func)


def _one_line(text: str) -> str:
    """Hydra's multi-line composition message as one line (dropping its stack-trace hint)."""
    keep = [ln.strip().rstrip(".") for ln in str(text).splitlines()
            if ln.strip() and not ln.strip().startswith(("full_key", "object_type", "Set the environment", "See http"))]
    return "; ".join(keep)


#: at most this many combinations of a sweep's values are composed to tell a bad fixed value
#: (every combination fails) from a bad swept one (some fail): each costs ~0.1 s
MAX_COMBINATIONS = 24
#: config groups: a swept group changes the keys under it (``line``, ``experiment`` and
#: ``ablation`` change keys anywhere)
_GROUPS = {"algo": ("algo",), "task": ("task",), "init": ("init",), "line": ("algo", "init"),
           "experiment": ("",), "ablation": ("",), "budget": ("",), "hparams_search": ("",), "debug": ("",)}


def check_overrides(overrides: list[str], multirun: bool = False, config: str = "config") -> str | None:
    """Parse, compose and validate the overrides before Hydra runs, so that a bad override is one
    line and nothing (no run dir, no sweep dir, no MLflow run) is made.

    A sweep (``eta=0.1,1``) is composed with its first values and validated as ``train``
    validates (:func:`dpnlab.config.validate`). Where that fails, further combinations of the
    swept values are tried (:data:`MAX_COMBINATIONS`): a fixed value that no combination can
    rescue (``learn.memory=4 eta=1,2``) is the sweep's error; a bad swept value
    (``eta=1,-1``) is left to its job, which the sweep table lists as invalid. Swept values
    that cannot be enumerated (an Optuna ``interval(...)``) are left to the sweeper.
    An unknown option of a config group gets Hydra's message on one line, with the available
    options. ``config``: the command's primary config (:data:`PRIMARY`). Returns the error line, or None.
    """
    for item in overrides:
        if item.split("=", 1)[0].strip() == "" and "=" in item:
            return f"override {item!r} has no key (key=value)"
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except HydraException as err:
        return _one_line(err) + _quote_hint(overrides)
    keys = [o.get_key_element().lstrip("+~") for o in parsed]
    if "branch" in keys:   # the rest is the checkpoint's: checked by the job (dpnlab.jobs.branch)
        try:
            check_branch_keys(keys)
        except ConfigError as err:
            return str(err)
    fixed: list[str] = []
    hydra_keys: list[str] = []
    swept: list[tuple[str, list[str]]] = []
    for o in parsed:
        key = o.get_key_element()
        if key == "hydra.sweeper.n_trials" and not o.is_sweep_override():
            n = o.value()
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                return f"hydra.sweeper.n_trials: must be an integer >= 1, got {o.input_line.split('=', 1)[1]!r}"
        if key.lstrip("+~").startswith(("hydra.", "hydra/")) and key != "hydra.searchpath":
            if not o.is_sweep_override():
                hydra_keys.append(o.input_line)   # launcher/sweeper settings: composed with Hydra's config below
            continue
        if multirun and o.is_sweep_override():
            try:
                values = list(itertools.islice(o.sweep_string_iterator(), MAX_COMBINATIONS))
            except HydraException:   # interval(...), glob(...): the sweeper's, composed with the default
                swept.append((key, []))
                continue
            if not values:
                return f"{key}: the sweep {o.input_line.split('=', 1)[1]} has no values"
            swept.append((key, [f"{key}={v}" for v in values]))
        else:
            fixed.append(o.input_line)
    choices = [values for _, values in swept if values]
    if "budget" in keys:   # each job's preset must have that budget, not only the first one's
        for combo in itertools.islice(itertools.product(*choices), MAX_COMBINATIONS):
            problem = _budget_problem(fixed + list(combo), config)
            if problem:
                return problem
    combos = itertools.islice(itertools.product(*choices), MAX_COMBINATIONS)
    first = _check_composed(fixed + list(next(combos)), first=True, config=config)
    if first is None and hydra_keys:
        first = _check_hydra(fixed + hydra_keys, multirun, config)
    if first is None or not swept:
        return first
    errors = [first]
    for combo in combos:   # is it the fixed values? then no combination of the swept ones passes
        problem = _check_composed(fixed + list(combo), first=False, config=config)
        if problem is None:
            return None
        errors.append(problem)
    swept_keys = [k.lstrip("+~") for k, _ in swept]
    related = lambda line: any(_under_key(line.split(":", 1)[0], k) for k in swept_keys)
    if len(set(errors)) == 1 or not any(related(e) for e in errors):
        return first   # the same error whatever the swept values: a fixed value's
    return None


def _under_key(error_key: str, swept: str) -> bool:
    """Does a swept key (or config group) decide the key an error names?"""
    prefixes = _GROUPS.get(swept, (swept,))
    return any(p == "" or error_key == p or error_key.startswith(p + ".") for p in prefixes)


def _composed(overrides: list[str], config: str, budget: bool = True):
    """``config`` composed with ``overrides`` and Hydra's own config, as the job will be; with
    ``budget``, a ``budget=`` the preset has no file for is a ConfigError
    (:func:`dpnlab.value_checks.check_budget`)."""
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module="dpnlab_conf", version_base=None):
            cfg = compose(config, overrides=overrides, return_hydra_config=True)
    finally:
        GlobalHydra.instance().clear()
    if budget:
        check_budget(OmegaConf.to_container(cfg.hydra.runtime.choices),
                     OmegaConf.to_container(cfg.hydra.overrides.task))   # unresolved: ${hydra:...} lines
    return cfg


def _check_composed(overrides: list[str], first: bool, config: str = "config") -> str | None:
    """Compose ``overrides`` and validate the result: the error line, or None. ``first``: the
    first combination, whose composition errors are reported; for later ones a composition
    error is left to Hydra (it is not what this check looks for)."""
    try:
        cfg = _composed(overrides, config)
        with open_dict(cfg):
            del cfg["hydra"]
        return _unresolvable(cfg) or _invalid(cfg, config)
    except ConfigError as err:
        return str(err)
    except MissingConfigException as err:   # unknown group option: one line, with the options
        return _missing_line(err) if first else None
    except (HydraException, ValueError, OmegaConfBaseException) as err:   # ValueError: e.g. `algo=1`
        return _one_line(f"{err}\n{err.__cause__ or ''}") if first else None


def _budget_problem(overrides: list[str], config: str) -> str | None:
    """``budget=cpu`` with a preset that has no cpu budget: one line (a composition error is
    :func:`_check_composed`'s to report)."""
    try:
        _composed(overrides, config)
    except ConfigError as err:
        return str(err)
    except (HydraException, ValueError, OmegaConfBaseException):
        return None
    return None


def _check_hydra(overrides: list[str], multirun: bool, config: str = "config") -> str | None:
    """Hydra's own keys (``hydra.run.dir=``, ``hydra/launcher=``) composed with Hydra's config
    and the job's dir resolved: a wrong one is one line here, where Hydra would print its
    message over several lines (and a dir it cannot name after an error in its error handler)."""
    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    try:
        OmegaConf.select(_composed(overrides, config, budget=False), key)   # resolves its interpolations
    except MissingConfigException as err:
        return _missing_line(err)
    except InterpolationResolutionError as err:
        return None if "HydraConfig was not set" in str(err) else f"{key}: {_one_line(err)}"
    except (HydraException, ValueError, OmegaConfBaseException) as err:
        return _one_line(f"{err}\n{err.__cause__ or ''}")
    return None


def _missing_line(err: MissingConfigException) -> str:
    """An unknown option of a config group: Hydra's message on one line, with the options."""
    lines = [ln for ln in str(err).split("Config search path")[0].splitlines() if ln.strip()]
    options = [ln.strip() for ln in lines if ln.startswith(("\t", " "))]
    head = [ln.strip().rstrip(":") for ln in lines if not ln.startswith(("\t", " "))
            and not ln.startswith(("Config search path", "Set the environment"))]
    return "; ".join(head[:2]) + (f": {', '.join(options)}" if options else "")


def _invalid(cfg, config: str = "config") -> str | None:
    """What :func:`dpnlab.config.validate` (the job's own check) says of the composed config;
    None where it needs what only a Hydra job knows (``${hydra:...}``: the job checks it)."""
    seeds = OmegaConf.select(cfg, "seeds", throw_on_missing=False)
    if seeds is not None and not isinstance(seeds, ListConfig):
        return f"seeds: must be a list of seeds, e.g. seeds=[0,1,2] (one seed: seed={seeds}), got {seeds!r}"
    try:
        validate_demo(cfg) if config == "demo" else validate(cfg)
    except ConfigError as err:
        return None if "HydraConfig was not set" in str(err) else str(err)
    return None


def _unresolvable(cfg) -> str | None:
    """An interpolation that cannot be resolved (an unset ``${oc.env:VAR}``), named by its key.
    Hydra would fail on it later with a long traceback, or while making the run dir's name.
    ``${hydra:...}`` is only known inside a Hydra job: left to the job."""
    try:
        OmegaConf.to_container(cfg, resolve=True)
    except InterpolationResolutionError as err:
        if "HydraConfig was not set" in str(err):
            return None
        return f"{err.full_key}: {str(err.msg).splitlines()[0]}"
    return None


def _quote_hint(overrides: list[str]) -> str:
    """A value with spaces: the shell split it, or Hydra's grammar needs it quoted."""
    if any(" " in o for o in overrides) or any("=" not in o and not o.startswith("-") for o in overrides):
        return ("; a value with spaces must be quoted for Hydra inside shell quotes, "
                "e.g. 'init.demo_file=\"/path/with spaces/demo.npz\"'")
    return ""


class _BadOption(Exception):
    pass


def _raise(message: str) -> None:
    raise _BadOption(message)


#: options that print and exit inside Hydra's parser (help, version): left to Hydra as they are
_PRINTING = ("-h", "--help", "--hydra-help", "--version", "-sc", "--shell-completion")


def _split_options(argv: list[str]) -> tuple[list[str], list[str], str | None]:
    """(Hydra's options, the overrides, an error line) of ``argv``, read by Hydra's own parser in
    any order (``--cfg job task=tshirt`` too): an unknown option or a bad value of one is one
    line here, not argparse's usage block."""
    if not any(a.startswith("-") for a in argv):
        return [], argv, None
    printing = [a for a in argv if a.split("=", 1)[0] in _PRINTING]   # they would print here, not in Hydra
    rest = [a for a in argv if a not in printing]
    parser = get_args_parser()   # Hydra's parser of @hydra.main's arguments
    parser.error = _raise
    try:
        overrides = list(parser.parse_intermixed_args(rest).overrides)
    except _BadOption as err:
        return [], [], str(err)
    options = list(rest)
    for item in overrides:
        options.remove(item)
    return printing + options, overrides, None


def _run_hydra(job_name: str, argv: list[str]) -> int:
    if any(a in ("-v", "--verbose") for a in argv):   # libraries' log lines on the terminal too (dpnlab.logs)
        # first: after an option such as `--cfg job`, Hydra's argparse takes no more overrides
        argv = ["++hydra.job_logging.filters.terminal.everything=true",
                "++hydra.hydra_logging.filters.terminal.everything=true",
                *(a for a in argv if a not in ("-v", "--verbose"))]
    flags = [a for a in argv if a in ("--multirun", "-m")]
    options, rest, problem = _split_options([a for a in argv if a not in ("--multirun", "-m")])
    if not problem and not options:
        problem = check_overrides(rest, multirun=len(flags) > 0, config=PRIMARY[job_name])
    if problem:
        print(f"dpnlab: error: {problem}", file=sys.stderr)
        return 2
    if not any(a.startswith("hydra/hydra_logging=") for a in rest):
        # Hydra's own lines (and, in a sweep, everything logged outside its jobs: alembic's
        # migrations, optuna's storage) as the job logging does it: dpnlab's on the terminal,
        # all of it in <sweep dir>/multirun.log (conf/hydra/hydra_logging/dpnlab.yaml)
        rest = ["hydra/hydra_logging=dpnlab", *rest]
    # options first: Hydra's parser takes the overrides as one run of arguments
    sys.argv = [f"dpnlab {job_name}", *options, *flags, f"hydra.job.name={job_name}", *rest]
    # the input passed: now the command's modules (torch, MLflow) load
    JobState = _command("dpnlab.jobs.job_info:JobState")
    sweep = importlib.import_module("dpnlab.commands.sweep")
    SweepSummary, report_sweep = sweep.SweepSummary, sweep.report_sweep
    app = hydra.main(version_base=None, config_path=_CONF, config_name=PRIMARY[job_name])(_command(HYDRA[job_name]))
    JobState.started = False
    SweepSummary.sweep_dir, SweepSummary.failed = None, 0
    try:
        app()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
        if SweepSummary.sweep_dir is not None and code != 0:
            # the launcher itself failed (e.g. a worker process was killed): still report the jobs
            report_sweep(SweepSummary.sweep_dir)
            return code
        # Hydra exits 1 for errors in the overrides/composition (unknown group option, bad
        # syntax, unknown key): those are input errors too, so they get code 2.
        return 2 if code == 1 and not JobState.started else code
    except KeyboardInterrupt:   # Ctrl-C / SIGTERM during a sweep: its jobs' runs and its parent end KILLED
        if SweepSummary.sweep_dir is not None:
            with deferred_signals():
                report_sweep(SweepSummary.sweep_dir, interrupted=True)
        raise
    except ValueError as err:  # Hydra's own argument checks (e.g. --cfg with --multirun)
        if JobState.started:
            raise
        print(f"dpnlab: error: {_one_line(err)}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    """Dispatch; Ctrl-C and SIGTERM anywhere end in one line and exit 130 / 143 (see guard)."""
    try:
        with signal_handlers():
            return _main(list(sys.argv[1:] if argv is None else argv))
    except KeyboardInterrupt as err:
        line, code = interrupted_line(err)
        print(line, file=sys.stderr)
        return code


def _main(argv: list[str]) -> int:
    if not argv:   # an error: the usage goes to stderr (with --help it is the answer: stdout)
        print(USAGE, file=sys.stderr)
        return 2
    if argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0
    if argv[0] in ("-V", "--version"):
        print(f"dpnlab {_version()}")
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "train":
        return _run_hydra("train", rest)
    if cmd == "sweep":
        code = _run_hydra("sweep", ["--multirun", *rest])
        return code or (1 if _command("dpnlab.commands.sweep:SweepSummary").failed else 0)
    if cmd == "demo":   # `mode=human` and `out=FILE` are short for demo.mode / demo.out
        rest = [f"demo.{a}" if a.split("=", 1)[0] in ("mode", "out") else a for a in rest]
        return _run_hydra("demo", rest)   # conf/demo.yaml names its log dir
    if cmd == "ui":
        return _command("dpnlab.commands.ui:ui")(rest)
    if cmd in PLAIN:   # commands with key=value arguments of their own (no Hydra job)
        return _command(PLAIN[cmd])(rest)
    print(f"dpnlab: error: unknown command {cmd!r}\n\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    # `python -m dpnlab.cli`: run the imported module's main, not this __main__ copy, so that
    # the state Hydra's callback sets on dpnlab.cli.SweepSummary is the state main() reads
    from dpnlab.cli import main as _main
    sys.exit(_main())
