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
    Phase,
    PhaseProgress,
    RunBusy,
    discard_own_dir,
    ended_run,
    interrupted_line,
    run_dir_lock,
)
from dpnlab.config import Config, ConfigError, to_flat_params, validate
from dpnlab.demos import DemoError
from dpnlab.rollout import save_strip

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
        return _train(cfg, out_dir, resume_state)


def _train(cfg: Config, out_dir: Path, resume_state: dict | None) -> dict[str, Any]:
    from dpnlab.loop import Run
    from dpnlab.tracking import Tracker, runs_root

    t_start = time.time()
    run = Run(cfg, _runs_root(out_dir, resume_state, runs_root()))   # env, demos, agent: ConfigError/DemoError
    try:   # before any run exists: a store that cannot be opened is one line, not a traceback
        tracker = Tracker(cfg.tracking.uri, cfg.tracking.experiment or cfg.task.experiment, cfg.tracking.artifacts)
    except Exception as err:
        raise ConfigError(f"tracking.uri: cannot open the store {cfg.tracking.uri} "
                          f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None
    phase = Phase()
    with ended_run(tracker, out_dir, phase):          # from here on the run ends FINISHED, FAILED or KILLED
        _phases(cfg, run, tracker, out_dir, resume_state, phase)
    return _write_summary(cfg, run, tracker, tracker.run_id, out_dir, "finished", time.time() - t_start)


def _runs_root(out_dir: Path, resume_state: dict | None, default: Path) -> Path:
    """Where the run keeps its demo cache: on resume the original run's (from its job.json),
    so that a resume from another directory leaves nothing there."""
    if resume_state is None:
        return default
    try:
        return Path(json.loads((out_dir / JOB).read_text())["runs_root"])
    except (OSError, ValueError, KeyError):
        return default


def _phases(cfg: Config, run, tracker, out_dir: Path, resume_state: dict | None, phase: Phase) -> None:
    """Start (or continue) the MLflow run, initialise, iterate, upload: everything inside the guard."""
    from dpnlab import console
    from dpnlab.loop import CHECKPOINT
    from dpnlab.metrics import Diverged
    from dpnlab.tracking import git_commit

    ckpt = out_dir / CHECKPOINT
    if resume_state is not None:
        phase("resume")
        run.load_checkpoint(resume_state)
        tracker.attach(resume_state["run_id"])
        tracker.log_missing(run.state.history)
    else:
        name = f"{cfg.algo.name}-eta{cfg.eta:g}-s{cfg.seed}"
        tags = {"mlflow.source.git.commit": git_commit(), "git_commit": git_commit(), "algo": cfg.algo.name,
                "task": cfg.task.name, "init": cfg.init.name, "status": "running",
                "out_dir": str(out_dir.resolve()), **hydra_tags()}
        tracker.start(name, to_flat_params(cfg), tags)
        (out_dir / JOB).write_text(json.dumps({"run_id": tracker.run_id, "tracking_uri": tracker.uri,
                                               "runs_root": str(run.root)}))
        run.save_checkpoint(ckpt, tracker.run_id)     # iteration 0: a run stopped from here on is resumable
    run_id = tracker.run_id
    if run.demo_batch is not None and run.state.iteration == 0 and len(run.memory) == 0:
        phase("initialisation")                       # Algorithm 2 (again, after a stop during it)
        try:
            run.initialise()
        except Diverged as err:
            err.iteration = 0
            raise
        run.save_checkpoint(ckpt, run_id)
        init_metrics = {"init/loss": run.init_loss,   # the demonstrator's level: a reference line of the report
                        "demo/avg_reward": float(run.demo_batch.rewards.float().mean())}
        tracker.set_tags({"demo_source": str(run.demo_source)})
        init_metrics = {k: v for k, v in init_metrics.items() if not math.isnan(v)}
        if init_metrics:
            tracker.log_metrics(init_metrics, step=0)
    title = f"{cfg.task.name} {cfg.algo.name} η={cfg.eta:g} seed={cfg.seed}"
    with console.RunProgress(cfg.iterations, cfg.learn.episodes, title) as bars:
        progress = PhaseProgress(bars, phase, cfg.learn.episodes)
        progress.start(run.state.iteration)
        for i in range(run.state.iteration, cfg.iterations):
            phase("iteration")
            metrics = run.iteration(progress)
            # checkpoint first, then metrics: a kill in between is repaired on resume
            phase("checkpoint")
            run.save_checkpoint(ckpt, run_id)
            tracker.log_metrics(metrics, step=run.state.samples)
            progress.iteration(i, run.state.samples, metrics)
    phase("artifacts")
    _log_artifacts(tracker, run, out_dir)


def _write_summary(cfg: Config, run, tracker, run_id: str, out_dir: Path, status: str, seconds: float) -> dict:
    last = run.state.history[-1] if run.state.history else {}
    summary = {"status": status, "algo": cfg.algo.name, "task": cfg.task.name, "eta": cfg.eta,
               "seed": cfg.seed, "samples": run.state.samples,
               "train/avg_reward": last.get("train/avg_reward", math.nan),
               "eval/avg_reward": last.get("eval/avg_reward", math.nan), "best eval": run.state.best_eval,
               "minutes": seconds / 60, "run_id": run_id, "tracking_uri": tracker.uri,
               "experiment": tracker.experiment_name, "out_dir": str(out_dir)}
    (out_dir / SUMMARY).write_text(json.dumps(summary, indent=1))
    return summary


RESUMABLE = {"resume", "iterations", "device", "threads"}   # may change on resume; the rest is the checkpoint's


def resolve_resume(cfg: Config, explicit: list[str]) -> tuple[Config, dict]:
    """The checkpoint named by ``resume`` (a run dir, a checkpoint file or an MLflow run id) and
    the config to continue with: the checkpoint's own, except for :data:`RESUMABLE` keys.
    A key given on the command line that contradicts the checkpoint is an error."""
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
    for item in explicit:
        key = item.lstrip("+~").split("=", 1)[0]
        if key in RESUMABLE or key.startswith("hydra") or key == "experiment":
            continue
        flat_key = f"{key}.name" if key in ("algo", "task", "init") else key
        if now_flat.get(flat_key) != old_flat.get(flat_key):
            raise ConfigError(f"resume: {key}={now_flat.get(flat_key)} contradicts the checkpoint's "
                              f"{key}={old_flat.get(flat_key)} ({state['path']})")
    if any(item.split("=", 1)[0] == "experiment" for item in explicit):
        preset = [item for item in explicit if item.split("=", 1)[0] == "experiment"][-1]   # the last one wins
        free = RESUMABLE | {"demo", "report", "note"}     # not part of what a run computes
        for key, value in now_flat.items():
            if key.split(".")[0] in free or key in ("tracking.uri", "tracking.artifacts"):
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
    old.resume = cfg.resume
    return old, state


def _log_artifacts(tracker, run, out_dir: Path) -> None:
    from dpnlab.loop import CHECKPOINT
    hydra_dir = out_dir / ".hydra"
    if hydra_dir.is_dir():
        tracker.log_artifact(hydra_dir, ".hydra")
    if run.cfg.tracking.checkpoint and (out_dir / CHECKPOINT).is_file():
        tracker.log_artifact(out_dir / CHECKPOINT, "checkpoints")
    try:
        frames = run.greedy_frames()
        strip = out_dir / "rollout.png"
        save_strip(frames, strip, f"greedy episode — {run.cfg.task.name} {run.cfg.algo.name}")
        tracker.log_artifact(strip, "figures")
    except Exception as err:  # a figure must never fail a finished run
        log.warning("rollout strip not saved: %s", err)


def _mlflow_status(cfg: Config, run_id: str) -> str | None:
    """The run's status in its store (None when it cannot be read)."""
    from dpnlab.tracking import open_store
    try:
        return open_store(cfg.tracking.uri).get_run(run_id).info.status
    except Exception:
        return None


def train_entry(dcfg: DictConfig) -> dict[str, Any] | None:
    """The ``@hydra.main`` function of ``train`` and ``sweep``: one job.

    Everything that can be checked is checked before :func:`train` creates the MLflow run; on
    a config error the Hydra run dir this job got is removed again (single runs: a sweep keeps
    each job's dir for its table)."""
    JobState.started = True
    from dpnlab.metrics import Diverged
    from dpnlab.preflight_checks import check_environment
    from dpnlab.tracking import resolve_uri
    multirun = hydra_tags().get("sweep_id") is not None
    try:
        cfg = validate(dcfg)
        state = None
        if cfg.resume:
            cfg, state = resolve_resume(cfg, explicit_overrides())
        cfg.tracking.uri = resolve_uri(cfg.tracking.uri)   # in the checkpoint: resume works from anywhere
        check_environment(cfg)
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
        if multirun:
            raise
        discard_own_dir(multirun)
        line, code = interrupted_line(err)
        print(line, file=sys.stderr)
        raise SystemExit(code) from None
    except Exception as err:
        if not multirun:
            raise
        log.exception("job failed")
        summary = {"status": "failed", "error": f"{type(err).__name__}: {err}".splitlines()[0]}
    if not multirun:
        from dpnlab import console
        console.print_run_summary(summary)
        uri = summary.get("tracking_uri", "")
        db = Path(uri.removeprefix("sqlite:///"))   # a bare `mlflow ui` opens ./mlflow.db: run it in db's folder
        where = (f"\n  see it at {uri}" if not uri.startswith("sqlite:")
                 else f"\n  open the UI: dpnlab ui   (or: cd {db.parent} && mlflow ui)" if db.name == "mlflow.db"
                 else f"\n  open the UI: dpnlab ui --uri {uri}")
        if "run_id" in summary and "experiment" in summary:
            console.console.print(f"MLflow run {summary['run_id']} in experiment '{summary['experiment']}' "
                                  f"at {uri}{where}")
    else:
        out = output_dir()
        out.mkdir(parents=True, exist_ok=True)
        if summary.get("status") != "finished" or not (out / SUMMARY).exists():
            keys = ("algo", "eta", "seed")
            summary = {k: OmegaConf.select(dcfg, k if k != "algo" else "algo.name") for k in keys} | summary
            (out / SUMMARY).write_text(json.dumps(summary, indent=1, default=str))
    from dpnlab.tune import JobResult  # a dict whose float() is the objective (hydra-optuna-sweeper)
    return JobResult(summary)
