"""``dpnlab train`` (and each job of ``dpnlab sweep``): one run tracked in MLflow, resumable.

:func:`train` is the orchestration (env + agent from :class:`dpnlab.loop.Run`, the MLflow run,
checkpoints at iteration boundaries, the final artifacts); :func:`resolve_resume` turns
``resume=`` into the checkpoint's own config; :func:`train_entry` is the Hydra job function.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from dpnlab.commands.common import JOB, SUMMARY, JobState, explicit_overrides, fail, hydra_tags, output_dir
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
    """
    from dpnlab import console
    from dpnlab.loop import CHECKPOINT, Run
    from dpnlab.metrics import Diverged
    from dpnlab.tracking import Tracker, git_commit, runs_root

    if resume_state is not None:
        out_dir = Path(resume_state["path"]).parent
    out_dir = out_dir or output_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    run = Run(cfg, runs_root())                       # env, demos, agent: may raise ConfigError/DemoError
    tracker = Tracker(cfg.tracking.uri, cfg.tracking.experiment or cfg.task.experiment, cfg.tracking.artifacts)
    if resume_state is not None:
        run.load_checkpoint(resume_state)
        run_id = resume_state["run_id"]
        tracker.attach(run_id)
        tracker.log_missing(run.state.history)
    else:
        name = f"{cfg.algo.name}-eta{cfg.eta:g}-s{cfg.seed}"
        tags = {"mlflow.source.git.commit": git_commit(), "git_commit": git_commit(), "algo": cfg.algo.name,
                "task": cfg.task.name, "init": cfg.init.name, "status": "running",
                "out_dir": str(out_dir.resolve()), **hydra_tags()}
        run_id = tracker.start(name, to_flat_params(cfg), tags)
        (out_dir / JOB).write_text(json.dumps({"run_id": run_id, "tracking_uri": tracker.uri}))
        run.initialise()
        init_metrics = {"init/loss": run.init_loss}
        if run.demo_batch is not None:   # the demonstrator's level: a reference line of the report
            init_metrics["demo/avg_reward"] = float(run.demo_batch.rewards.float().mean())
            tracker.set_tags({"demo_source": str(run.demo_source)})
        init_metrics = {k: v for k, v in init_metrics.items() if not math.isnan(v)}
        if init_metrics:
            tracker.log_metrics(init_metrics, step=0)
    status, status_tag = "FAILED", "failed"
    try:
        title = f"{cfg.task.name} {cfg.algo.name} η={cfg.eta:g} seed={cfg.seed}"
        with console.RunProgress(cfg.iterations, cfg.learn.episodes, title) as progress:
            progress.start(run.state.iteration)
            for i in range(run.state.iteration, cfg.iterations):
                metrics = run.iteration(progress)
                # checkpoint first, then metrics: a kill in between is repaired on resume
                run.save_checkpoint(out_dir / CHECKPOINT, run_id)
                tracker.log_metrics(metrics, step=run.state.samples)
                progress.iteration(i, run.state.samples, metrics)
        _log_artifacts(tracker, run, out_dir)
        status, status_tag = "FINISHED", "finished"
    except Diverged as err:
        status_tag = "diverged"
        tracker.set_tags({"diverged": err.reason, "diverged_iteration": str(err.iteration)})
        raise
    except KeyboardInterrupt:
        status, status_tag = "KILLED", "killed"
        raise
    finally:
        tracker.set_tags({"status": status_tag})
        tracker.finish(status)
    return _write_summary(cfg, run, tracker, run_id, out_dir, status_tag, time.time() - t_start)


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


def train_entry(dcfg: DictConfig) -> dict[str, Any] | None:
    """The ``@hydra.main`` function of ``train`` and ``sweep``: one job."""
    JobState.started = True
    from dpnlab.metrics import Diverged
    multirun = hydra_tags().get("sweep_id") is not None
    try:
        cfg = validate(dcfg)
        state = None
        if cfg.resume:
            cfg, state = resolve_resume(cfg, explicit_overrides())
            done = int(state["loop"]["iteration"])
            if done >= cfg.iterations:
                print(f"run {state['run_id']} already finished ({done}/{cfg.iterations} iterations): nothing to do")
                return {"status": "finished", "run_id": state["run_id"]}
        summary = train(cfg, resume_state=state)
    except (ConfigError, DemoError) as err:
        if not multirun:
            fail(str(err))
        summary = {"status": "invalid", "error": str(err)}
    except Diverged as err:
        msg = f"diverged at iteration {err.iteration}: {err.reason} (MLflow run marked FAILED)"
        if not multirun:
            fail(msg, code=3)
        summary = {"status": "diverged", "error": msg}
    except Exception as err:
        if not multirun:
            raise
        log.exception("job failed")
        summary = {"status": "failed", "error": f"{type(err).__name__}: {err}".splitlines()[0]}
    if not multirun:
        from dpnlab import console
        console.print_run_summary(summary)
        uri = summary.get("tracking_uri", "")
        where = (f"\n  open the UI: dpnlab ui   (or: mlflow ui --backend-store-uri {uri} --workers 1)"
                 if uri.startswith("sqlite:") else f"\n  see it at {uri}")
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
    return summary
