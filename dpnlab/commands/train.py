"""``dpnlab train`` (and each job of ``dpnlab sweep``): one run tracked in MLflow, resumable.

:func:`train` is the orchestration (env + agent from :class:`dpnlab.loop.Run`, the MLflow run,
checkpoints at iteration boundaries, the final artifacts); :func:`resolve_resume` turns
``resume=`` into the checkpoint's own config; :func:`train_entry` is the Hydra job function.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from dpnlab.commands.common import JOB, SUMMARY, JobState, explicit_overrides, fail, hydra_tags, output_dir
from dpnlab.commands.guard import (
    RunBusy,
    discard_own_dir,
    handlers_installed,
    interrupted_line,
    run_dir_lock,
    signal_handlers,
)
from dpnlab.config import Config, ConfigError, to_flat_params, validate
from dpnlab.demos import DemoError

log = logging.getLogger("dpnlab")


# ---------------------------------------------------------------------------------- train
def train(cfg: Config, out_dir: Path | None = None, resume_state: dict | None = None) -> dict[str, Any]:
    """One run of Algorithm 1 (or 2 with init=demo), tracked in MLflow. Returns the summary.

    With ``resume_state`` (a checkpoint from :func:`dpnlab.loop.read_checkpoint`) the run
    continues where the checkpoint left it, in the same MLflow run and the same output dir:
    params are not logged again, and metrics of iterations the store missed (a kill between
    the checkpoint and the metric write) are logged from the checkpoint's history.
    The output dir is locked (:func:`run_dir_lock`) while the run is alive.
    """
    if resume_state is not None:
        out_dir = Path(resume_state["path"]).parent
    out_dir = out_dir or output_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    with run_dir_lock(out_dir):
        return _train(cfg, [(cfg, out_dir, resume_state)], single=True)[0]


def _train(cfg: Config, specs: list[tuple[Config, Path, dict | None]], single: bool,
           group_tags: dict[str, str] | None = None) -> list[dict[str, Any]]:
    """The runs of ``specs`` (config, output dir, checkpoint or None) as one group; their summaries."""
    from dpnlab.commands.phases import Member, guarded, run_phases
    from dpnlab.group import Group
    from dpnlab.loop import Run
    from dpnlab.tracking import runs_root

    t_start = time.time()
    runs = [Run(c, _runs_root(d, st, runs_root())) for c, d, st in specs]   # env, demos, agent: ConfigError/DemoError
    members = [Member(run, _tracker(c), d, st) for run, (c, d, st) in zip(runs, specs)]

    def make_group():
        return runs[0].group if single else Group(runs, precision=runs[0].precision)

    with guarded(members):          # from here on each run ends FINISHED, FAILED or KILLED
        run_phases(cfg, members, make_group, single, group_tags)
    return [_write_summary(m.run.cfg, m.run, m.tracker, m.tracker.run_id, m.out_dir,
                           "diverged" if m.diverged else "finished", time.time() - t_start,
                           str(m.diverged) if m.diverged else None) for m in members]


def _tracker(cfg: Config):
    """The run's store entry; a store that cannot be opened is one line, before any run exists."""
    from dpnlab.tracking import Tracker
    try:
        return Tracker(cfg.tracking.uri, cfg.tracking.experiment or cfg.task.experiment, cfg.tracking.artifacts)
    except Exception as err:
        raise ConfigError(f"tracking.uri: cannot open the store {cfg.tracking.uri} "
                          f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None


def _runs_root(out_dir: Path, resume_state: dict | None, default: Path) -> Path:
    """Where the run keeps its demo cache: on resume the original run's (from its job.json),
    so that a resume from another directory leaves nothing there."""
    if resume_state is None:
        return default
    try:
        return Path(json.loads((out_dir / JOB).read_text())["runs_root"])
    except (OSError, ValueError, KeyError):
        return default


def _write_summary(cfg: Config, run, tracker, run_id: str, out_dir: Path, status: str, seconds: float,
                   error: str | None = None) -> dict:
    last = run.state.history[-1] if run.state.history else {}
    summary = {"status": status, "algo": cfg.algo.name, "task": cfg.task.name, "eta": cfg.eta,
               "seed": cfg.seed, "samples": run.state.samples,
               "train/avg_reward": last.get("train/avg_reward", math.nan),
               "eval/avg_reward": last.get("eval/avg_reward", math.nan), "best eval": run.state.best_eval,
               "minutes": seconds / 60, "run_id": run_id, "tracking_uri": tracker.uri,
               "experiment": tracker.experiment_name, "out_dir": str(out_dir)}
    if error:
        summary["error"] = error
    (out_dir / SUMMARY).write_text(json.dumps(summary, indent=1))
    return summary


# may change on resume; the rest is the checkpoint's
RESUMABLE = {"resume", "iterations", "device", "threads", "learn.stack"}


def resolve_resume(cfg: Config, explicit: list[str], group: bool = False) -> tuple[Config, dict]:
    """The checkpoint named by ``resume`` (a run dir, a checkpoint file or an MLflow run id) and
    the config to continue with: the checkpoint's own, except for :data:`RESUMABLE` keys.
    A key given on the command line that contradicts the checkpoint is an error (``seeds``, and
    with ``group`` ``seed``, are the group's: :func:`resolve_group_resume`)."""
    import re

    from dpnlab.loop import read_checkpoint
    target = str(cfg.resume)
    path = Path(target)
    if not path.exists() and re.fullmatch(r"[0-9a-f]{32}", target):
        from mlflow.tracking import MlflowClient

        from dpnlab.tracking import default_uri
        uri = cfg.tracking.uri or default_uri()
        if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).is_file():
            raise ConfigError(f"resume: no MLflow run {target}: there is no store at {uri}")
        try:
            tags = MlflowClient(uri).get_run(target).data.tags
        except Exception:
            raise ConfigError(f"resume: no MLflow run {target} in {uri}") from None
        if "out_dir" not in tags:
            raise ConfigError(f"resume: MLflow run {target} has no out_dir tag (not a dpnlab run)")
        path = Path(tags["out_dir"])
    state = read_checkpoint(path)
    saved = state["config"]
    task = saved["task"]
    saved["task"] = {k: task[k] for k in ("name", "env_id", "experiment")} | task.get("kwargs", {})
    try:
        old = validate(saved)
    except ConfigError as err:
        raise ConfigError(f"checkpoint {state['path']}: its config is invalid here ({err})") from None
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
        free = RESUMABLE | {"demo", "report", "note", "seeds"} | ({"seed"} if group else set())   # not computed
        for key, value in now_flat.items():
            if key.split(".")[0] in free or key in free or key in ("tracking.uri", "tracking.artifacts"):
                continue
            if value != old_flat.get(key, value):
                raise ConfigError(f"resume: {preset} contradicts the checkpoint ({key}={value}, the checkpoint's "
                                  f"{old_flat.get(key)}): a resumed run keeps its own config; drop {preset}")
    if not old.tracking.uri:   # a checkpoint from before the URI was recorded: the job's own file has it
        job = Path(state["path"]).parent / JOB
        try:
            old.tracking.uri = json.loads(job.read_text())["tracking_uri"]
        except (OSError, ValueError, KeyError):
            pass
    given = {item.split("=", 1)[0] for item in explicit}
    for key in ("iterations", "device", "threads"):
        if key in given:
            setattr(old, key, getattr(cfg, key))
    if "learn.stack" in given:   # how the updates run, not what they compute (equal to float tolerance)
        old.learn.stack = cfg.learn.stack
    old.resume = cfg.resume
    return old, state


def _mlflow_status(cfg: Config, run_id: str) -> str | None:
    """The run's status in its store (None when it cannot be read)."""
    from dpnlab.tracking import open_store
    try:
        return open_store(cfg.tracking.uri).get_run(run_id).info.status
    except Exception:
        return None


def _job(cfg: Config, multirun: bool) -> dict[str, Any]:
    """Resolve ``resume=``, check the environment, train: one run, or a group of seeds."""
    from dpnlab.commands.group_job import group_result, group_summary, resolve_group_resume, train_group
    from dpnlab.preflight_checks import check_environment
    from dpnlab.tracking import resolve_uri
    explicit = explicit_overrides()
    keys = {item.lstrip("+~").split("=", 1)[0] for item in explicit}
    if cfg.seeds and not cfg.resume and "seed" in keys:
        raise ConfigError(f"seed={cfg.seed} and seeds={list(cfg.seeds)} both given: seeds trains those seeds and "
                          "seed would be dropped; drop seed (or put it in seeds)")
    state, states = None, None
    resumed_group = resolve_group_resume(cfg, explicit) if cfg.resume else None
    if resumed_group is not None:
        cfg, states = resumed_group
    elif cfg.resume:
        cfg, state = resolve_resume(cfg, explicit)
    cfg.tracking.uri = resolve_uri(cfg.tracking.uri)   # in the checkpoint: resume works from anywhere
    check_environment(cfg)
    if resumed_group is not None:
        group_dir = Path(str(cfg.resume))
        if states:
            rows = train_group(cfg, out_dir=group_dir, resume_states=states)
        else:
            rows = group_summary(group_dir, cfg)
            done = all(r.get("status") == "finished" for r in rows)
            print(f"group {group_dir} already finished: nothing to do" if done else
                  f"group {group_dir}: nothing left to resume (seeds that ended diverged stay ended)")
        discard_own_dir(multirun)
        return group_result(group_dir, rows)
    if cfg.seeds:
        out = output_dir()
        return group_result(out, train_group(cfg, out_dir=out))
    if state is not None:
        done = int(state["loop"]["iteration"])
        # a run whose last phase (artifacts) was cut off is not finished: resume repeats that phase
        if done >= cfg.iterations and _mlflow_status(cfg, state["run_id"]) == "FINISHED":
            print(f"run {state['run_id']} already finished ({done}/{cfg.iterations} iterations): nothing to do")
            discard_own_dir(multirun)
            return {"status": "finished", "run_id": state["run_id"]}
    summary = train(cfg, resume_state=state)
    if state is not None:
        discard_own_dir(multirun)   # the resumed run wrote to its own dir, not to this invocation's
    return summary


def train_entry(dcfg: DictConfig) -> dict[str, Any] | None:
    """The ``@hydra.main`` function of ``train`` and ``sweep``: one job.

    Everything that can be checked is checked before :func:`train` creates the MLflow run; on
    a config error the Hydra run dir this job got is removed again (single runs: a sweep keeps
    each job's dir for its table)."""
    JobState.started = True
    # in a launcher's worker process (joblib/loky, submitit) dpnlab's entry point never ran: the
    # job installs the handlers itself, so SIGTERM there also ends the run KILLED (issue 18)
    worker = not handlers_installed()
    with signal_handlers():
        return _entry(dcfg, worker)


def _entry(dcfg: DictConfig, worker: bool) -> dict[str, Any] | None:
    from dpnlab.metrics import Diverged
    multirun = hydra_tags().get("sweep_id") is not None
    try:
        summary = _job(validate(dcfg), multirun)
    except (ConfigError, DemoError, RunBusy) as err:
        if not multirun:
            discard_own_dir(multirun)
            fail(str(err))
        summary = {"status": "invalid", "error": str(err)}
    except Diverged as err:
        where = "during demo initialisation" if err.iteration == 0 else f"at iteration {err.iteration}"
        msg = f"diverged {where}: {err.reason} (MLflow run marked FAILED)"
        if not multirun:
            fail(msg, code=3)
        summary = {"status": "diverged", "error": msg}
    except KeyboardInterrupt as err:   # Ctrl-C or SIGTERM: the guard marked the run KILLED
        if multirun and worker:         # this worker's job ends killed; the sweep's table says so
            line, _ = interrupted_line(err)
            print(line, file=sys.stderr)
            summary = {"status": "killed", "error": line.removeprefix("dpnlab: ")}
        elif multirun:                  # the sweep's own process (basic launcher): the sweep stops
            raise
        else:
            discard_own_dir(multirun)
            line, code = interrupted_line(err)
            print(line, file=sys.stderr)
            raise SystemExit(code) from None
    except Exception as err:
        if not multirun:
            raise
        log.exception("job failed")
        summary = {"status": "failed", "error": f"{type(err).__name__}: {err}".splitlines()[0]}
    rows = summary.pop("group_rows", None)
    if not multirun:
        from dpnlab import console
        if rows is None:
            console.print_run_summary(summary)
        else:
            console.print_group_summary(rows)
        uri = summary.get("tracking_uri", "")
        db = Path(uri.removeprefix("sqlite:///"))   # a bare `mlflow ui` opens ./mlflow.db: run it in db's folder
        where = (f"\n  see it at {uri}" if not uri.startswith("sqlite:")
                 else f"\n  open the UI: dpnlab ui   (or: cd {db.parent} && mlflow ui)" if db.name == "mlflow.db"
                 else f"\n  open the UI: dpnlab ui --uri {uri}")
        if "run_id" in summary and "experiment" in summary:
            console.console.print(f"MLflow run {summary['run_id']} in experiment '{summary['experiment']}' "
                                  f"at {uri}{where}")
        elif rows is not None and summary.get("experiment"):
            console.console.print(f"MLflow runs of group {summary['group']} (tag group) in experiment "
                                  f"'{summary['experiment']}' at {uri}{where}")
        if rows is not None and summary.get("status") != "finished":
            fail(f"group {summary['group']}: {summary.get('error', summary['status'])}", code=3)
    else:
        out = output_dir()
        out.mkdir(parents=True, exist_ok=True)
        if summary.get("status") != "finished" or not (out / SUMMARY).exists():
            keys = ("algo", "eta", "seed")
            summary = {k: OmegaConf.select(dcfg, k if k != "algo" else "algo.name") for k in keys} | summary
            (out / SUMMARY).write_text(json.dumps(summary, indent=1, default=str))
    from dpnlab.tune import JobResult  # a dict whose float() is the objective (hydra-optuna-sweeper)
    return JobResult(summary)
