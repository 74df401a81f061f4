"""``dpnlab train`` (and each job of ``dpnlab sweep``): one run, or a group of seeds, tracked in
MLflow, resumable.

:func:`train_entry` is the Hydra job function; :func:`_job` resolves ``resume=``
(:mod:`dpnlab.jobs.resume`) or ``branch=`` (:mod:`dpnlab.jobs.branch`), checks this
machine (:mod:`dpnlab.preflight`) and trains: one run (:func:`train`) or a group
(:func:`dpnlab.jobs.group_job.train_group`), both through the one train path
:func:`dpnlab.jobs.tracked_run.train_members`.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from dpnlab import console
from dpnlab.config import Config, validate
from dpnlab.errors import ConfigError, DemoError, Diverged, NoSpace, RunBusy
from dpnlab.jobs.branch import resolve_branch
from dpnlab.jobs.ending import (
    discard_own_dir,
    handlers_installed,
    interrupted_line,
    no_space_line,
    run_dir_lock,
    signal_handlers,
)
from dpnlab.jobs.group_job import group_result, group_summary, resolve_group_resume, train_group
from dpnlab.jobs.job_info import JobState, explicit_overrides, fail, hydra_tags, output_dir
from dpnlab.jobs.resume import resolve_resume
from dpnlab.jobs.tracked_run import train_members, write_summary
from dpnlab.preflight import check_environment
from dpnlab.rundir import SUMMARY
from dpnlab.store.tracking import open_store, resolve_uri
from dpnlab.tune import JobResult  # a dict whose float() is the objective (hydra-optuna-sweeper)

log = logging.getLogger("dpnlab")


# ---------------------------------------------------------------------------------- train
def train(cfg: Config, out_dir: Path | None = None, resume_state: dict | None = None,
          branch_state: dict | None = None) -> dict[str, Any]:
    """One run of Algorithm 1 (or 2 with init=demo), tracked in MLflow. Returns the summary.

    With ``resume_state`` (a checkpoint from :func:`dpnlab.seed_run.read_checkpoint`) the run
    continues where the checkpoint left it, in the same MLflow run and the same output dir:
    params are not logged again, and metrics of iterations the store missed (a kill between
    the checkpoint and the metric write) are logged from the checkpoint's history.
    With ``branch_state`` (:func:`dpnlab.jobs.branch.resolve_branch`) a new run in its own
    dir starts from that checkpoint's state. The output dir is locked (:func:`run_dir_lock`)
    while the run is alive.
    """
    if resume_state is not None:
        out_dir = Path(resume_state["path"]).parent
    out_dir = out_dir or output_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    with run_dir_lock(out_dir):
        (member,) = train_members(cfg, [(cfg, out_dir, resume_state if branch_state is None else branch_state)])
        if member.diverged is not None:   # a single run's divergence is the job's (exit code 3)
            raise member.diverged
        return write_summary(member)


def _mlflow_status(cfg: Config, run_id: str) -> str | None:
    """The run's status in its store (None when it cannot be read)."""
    try:
        return open_store(cfg.tracking.uri).get_run(run_id).info.status
    except Exception:
        return None


def _job(cfg: Config, multirun: bool) -> dict[str, Any]:
    """Resolve ``resume=`` or ``branch=``, check the environment, train: one run, or a group of seeds."""
    explicit = explicit_overrides()
    keys = {item.lstrip("+~").split("=", 1)[0] for item in explicit}
    if cfg.seeds and not cfg.resume and "seed" in keys:
        raise ConfigError(f"seed={cfg.seed} and seeds={list(cfg.seeds)} both given: seeds trains those seeds and "
                          "seed would be dropped; drop seed (or put it in seeds)")
    state, states, branch = None, None, None
    resumed_group = resolve_group_resume(cfg, explicit) if cfg.resume and not cfg.branch else None
    if cfg.branch:
        cfg, branch = resolve_branch(cfg, explicit)
    elif resumed_group is not None:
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
    if branch is not None:
        return train(cfg, branch_state=branch)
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
    # job installs the handlers itself, so SIGTERM there also ends the run KILLED
    worker = not handlers_installed()
    with signal_handlers():
        return _entry(dcfg, worker)


def _entry(dcfg: DictConfig, worker: bool) -> dict[str, Any] | None:
    multirun = hydra_tags().get("sweep_id") is not None
    try:
        summary = _job(validate(dcfg), multirun)
    except (ConfigError, DemoError, RunBusy) as err:
        if not multirun:
            discard_own_dir(multirun)
            fail(str(err))
        summary = {"status": "invalid", "error": str(err)}
    except NoSpace as err:   # a full disk under the checkpoint, the store or the artifacts: the run ended FAILED
        msg = no_space_line(err)
        if not multirun:
            discard_own_dir(multirun)
            fail(msg, code=1)
        summary = {"status": "failed", "error": msg}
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
    return JobResult(summary)
