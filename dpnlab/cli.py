"""``dpnlab`` command line: ``train``, ``sweep``, ``demo``, ``ui``.

``train``/``sweep``/``demo`` are one ``@hydra.main`` app each; the console script picks the
subcommand, rewrites ``sys.argv`` (``sweep`` adds ``--multirun``) and calls it, so Hydra's
multirun, launchers (joblib, submitit) and output dirs all work. Errors in the user's input
are one line on stderr and exit code 2, raised before any MLflow run exists.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from dpnlab.config import Config, ConfigError, to_flat_params, validate
from dpnlab.demos import DemoError

log = logging.getLogger("dpnlab")
USAGE = """usage: dpnlab <command> [hydra overrides...]

commands:
  train   one run            dpnlab train task=reacher algo=ddpn task.n_dof=15 seed=1
  sweep   Hydra multirun     dpnlab sweep eta=0.01,0.1,1 seed=0,1,2 algo=dpn,ddpn [hydra/launcher=joblib]
  demo    record demos       dpnlab demo task=handkerchief [mode=human] [out=FILE] [learn.demo_samples=300]
  ui      MLflow UI          dpnlab ui [--port 5000] [--uri sqlite:///...]

options of the Hydra commands: --cfg job (print the config), --help (Hydra's help), -m/--multirun
"""

_job_started = False   # set once a Hydra job function is entered: distinguishes override errors
SUMMARY = "summary.json"   # a job's result, in its output dir (read by the sweep table)
JOB = "job.json"           # written at a job's start: its MLflow run id (to mark killed jobs)


def _fail(msg: str, code: int = 2) -> None:
    print(f"dpnlab: error: {msg}", file=sys.stderr)
    raise SystemExit(code)


def _output_dir() -> Path:
    try:
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # outside @hydra.main (Compose API in tests)
        from dpnlab.tracking import runs_root
        return runs_root() / "jobs" / time.strftime("%Y%m%d-%H%M%S")


def _hydra_tags() -> dict[str, str]:
    try:
        hc = HydraConfig.get()
    except ValueError:
        return {"overrides": ""}
    tags = {"overrides": " ".join(hc.overrides.task)}
    if str(hc.mode) == "RunMode.MULTIRUN":
        tags["sweep_id"] = Path(hc.sweep.dir).name
        tags["sweep_dir"] = str(Path(hc.sweep.dir).resolve())
        tags["job_num"] = str(hc.job.num)
    return tags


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
    out_dir = out_dir or _output_dir()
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
                "out_dir": str(out_dir.resolve()), **_hydra_tags()}
        run_id = tracker.start(name, to_flat_params(cfg), tags)
        (out_dir / JOB).write_text(json.dumps({"run_id": run_id, "tracking_uri": tracker.uri}))
        run.initialise()
        if not math.isnan(run.init_loss):
            tracker.log_metrics({"init/loss": run.init_loss}, step=0)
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


def save_strip(frames, path: Path, title: str) -> Path:
    """Frames side by side with their step numbers (like the paper's Figs. 8 and 10)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = len(frames)
    fig, axes = plt.subplots(1, n, figsize=(1.6 * n, 1.9), squeeze=False)
    for k, (ax, f) in enumerate(zip(axes[0], frames)):
        ax.imshow(f.squeeze(), cmap="gray" if f.ndim == 2 or f.shape[-1] == 1 else None)
        ax.set_title(f"{k}", fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _explicit_overrides() -> list[str]:
    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:
        return []


def _train_entry(dcfg: DictConfig) -> dict[str, Any] | None:
    global _job_started
    _job_started = True
    from dpnlab.metrics import Diverged
    multirun = _hydra_tags().get("sweep_id") is not None
    try:
        cfg = validate(dcfg)
        state = None
        if cfg.resume:
            cfg, state = resolve_resume(cfg, _explicit_overrides())
            done = int(state["loop"]["iteration"])
            if done >= cfg.iterations:
                print(f"run {state['run_id']} already finished ({done}/{cfg.iterations} iterations): nothing to do")
                return {"status": "finished", "run_id": state["run_id"]}
        summary = train(cfg, resume_state=state)
    except (ConfigError, DemoError) as err:
        if not multirun:
            _fail(str(err))
        summary = {"status": "invalid", "error": str(err)}
    except Diverged as err:
        msg = f"diverged at iteration {err.iteration}: {err.reason} (MLflow run marked FAILED)"
        if not multirun:
            _fail(msg, code=3)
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
        out = _output_dir()
        out.mkdir(parents=True, exist_ok=True)
        if summary.get("status") != "finished" or not (out / SUMMARY).exists():
            keys = ("algo", "eta", "seed")
            summary = {k: OmegaConf.select(dcfg, k if k != "algo" else "algo.name") for k in keys} | summary
            (out / SUMMARY).write_text(json.dumps(summary, indent=1, default=str))
    return summary


class SweepSummary(Callback):
    """Hydra callback: at the end of a multirun, a table of the jobs' statuses and results.

    Each job writes ``job.json`` (its MLflow run id) when it starts and ``summary.json`` when it
    ends, whatever launcher ran it (basic, joblib, submitit), so the table is read from disk,
    not from the launcher's return values. A job with the first and not the second was killed:
    its MLflow run is marked KILLED instead of staying RUNNING forever.
    """

    failed = 0
    sweep_dir: Path | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        SweepSummary.sweep_dir = Path(config.hydra.sweep.dir)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        report_sweep(Path(config.hydra.sweep.dir))


def report_sweep(sweep_dir: Path) -> list[dict]:
    """Print the sweep table from the job dirs; mark killed jobs' runs; count the failures."""
    from dpnlab import console
    rows = []
    for job_dir in sorted((d for d in sweep_dir.glob("*") if (d / ".hydra").is_dir()),
                          key=lambda d: (len(d.name), d.name)):
        summary, started = job_dir / SUMMARY, job_dir / JOB
        try:
            row = json.loads(summary.read_text()) if summary.is_file() else {"status": "killed"}
        except (OSError, json.JSONDecodeError):
            row = {"status": "unreadable"}
        if row["status"] == "killed" and started.is_file():
            _mark_killed(json.loads(started.read_text()))
        if "algo" not in row:
            job_cfg = OmegaConf.load(job_dir / ".hydra" / "config.yaml")
            row |= {"algo": job_cfg.algo.name, "eta": job_cfg.eta, "seed": job_cfg.seed}
        rows.append({"job": job_dir.name.split("-")[0], **row})
    console.print_sweep_summary(rows)
    SweepSummary.failed = sum(r.get("status") != "finished" for r in rows)
    console.console.print(f"sweep dir: {sweep_dir}")
    return rows


def _mark_killed(job: dict) -> None:
    from dpnlab.tracking import Tracker
    try:
        t = Tracker(job["tracking_uri"], "unused")
        t.run_id = job["run_id"]
        if t.client.get_run(t.run_id).info.status == "RUNNING":
            t.set_tags({"status": "killed"})
            t.finish("KILLED")
    except Exception as err:  # the table matters more than the mark
        log.warning("could not mark run %s killed: %s", job.get("run_id"), err)


# ---------------------------------------------------------------------------------- demo
def _demo_entry(dcfg: DictConfig) -> None:
    global _job_started
    _job_started = True
    from rich.progress import track  # noqa: F401

    from dpnlab import demos
    from dpnlab.loop import make_env
    from dpnlab.tracking import runs_root
    try:
        cfg = validate(dcfg)
        env = make_env(cfg, render_mode="rgb_array" if cfg.demo.mode == "human" else None)
    except ConfigError as err:
        _fail(str(err))
    meta = demos.env_meta(env, cfg.task.env_id, cfg.task.kwargs)
    n = cfg.learn.demo_samples
    out = Path(cfg.demo.out) if cfg.demo.out else runs_root() / "demos" / f"{cfg.task.name}-{cfg.demo.mode}-L{n}.npz"
    chooser = demos.scripted_chooser if cfg.demo.mode == "scripted" else demos.human_chooser
    try:
        batch = demos.record(env, n, cfg.learn.steps, cfg.seed, chooser)
    except DemoError as err:
        _fail(str(err))
    demos.save(out, batch, meta)
    print(f"{len(batch)} transitions, mean reward/step {float(batch.rewards.mean()):+.4f} -> {out}\n"
          f"  use them: dpnlab train task={cfg.task.name} init=demo init.demo_file={out}")


# ---------------------------------------------------------------------------------- ui
def ui(argv: list[str]) -> int:
    """The MLflow UI on 127.0.0.1 against the dpnlab store: one worker, job execution off
    (the defaults start 4 workers and a job runner: ≈3 GB on a laptop)."""
    import argparse

    from dpnlab.tracking import default_uri, runs_root
    p = argparse.ArgumentParser(prog="dpnlab ui")
    p.add_argument("--port", type=int, default=5000)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--uri", default=None, help="backend store (default: the embedded sqlite store)")
    a = p.parse_args(argv)
    uri = a.uri or default_uri()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host", a.host,
           "--port", str(a.port), "--workers", "1", "--default-artifact-root", (runs_root() / "artifacts").as_uri()]
    print(f"MLflow UI on http://{a.host}:{a.port}  (store {uri})", flush=True)
    os.execve(sys.executable, cmd, env)   # become the server: signals reach it (and its workers) directly


# ---------------------------------------------------------------------------------- dispatch
_CONF = "pkg://dpnlab_conf"
train_app = hydra.main(version_base=None, config_path=_CONF, config_name="config")(_train_entry)
demo_app = hydra.main(version_base=None, config_path=_CONF, config_name="config")(_demo_entry)


def _one_line(text: str) -> str:
    """Hydra's multi-line composition message as one line (dropping its stack-trace hint)."""
    keep = [ln.strip().rstrip(".") for ln in str(text).splitlines()
            if ln.strip() and not ln.strip().startswith(("full_key", "object_type", "Set the environment", "See http"))]
    return "; ".join(keep)


def preflight(overrides: list[str], multirun: bool = False) -> str | None:
    """Parse and compose the overrides before Hydra runs, so that a bad override is one line.

    Sweep overrides (``eta=0.1,1``) are checked with their first value. An unknown option of
    a config group gets Hydra's message on one line, with the available options.
    Returns the error line, or None.
    """
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException, MissingConfigException

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except HydraException as err:
        return _one_line(err)
    first = []
    for o in parsed:
        key = o.get_key_element()
        if key.lstrip("+~").startswith(("hydra.", "hydra/")) and key != "hydra.searchpath":
            continue   # launcher/sweeper settings: Hydra checks them itself
        sweep = multirun and o.is_sweep_override()
        first.append(f"{key}={next(iter(o.sweep_string_iterator()))}" if sweep else o.input_line)
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module="dpnlab_conf", version_base=None):
            compose("config", overrides=first)
    except MissingConfigException as err:   # unknown group option: one line, with the options
        lines = [ln for ln in str(err).split("Config search path")[0].splitlines() if ln.strip()]
        options = [ln.strip() for ln in lines if ln.startswith(("\t", " "))]
        head = [ln.strip().rstrip(":") for ln in lines if not ln.startswith(("\t", " "))
                and not ln.startswith(("Config search path", "Set the environment"))]
        return "; ".join(head[:2]) + (f": {', '.join(options)}" if options else "")
    except HydraException as err:
        return _one_line(f"{err}\n{err.__cause__ or ''}")
    finally:
        GlobalHydra.instance().clear()
    return None


def _run_hydra(app, argv: list[str], job_name: str) -> int:
    global _job_started
    _job_started = False
    flags = [a for a in argv if a in ("--multirun", "-m")]
    if not any(a.startswith("-") and a not in ("--multirun", "-m") for a in argv):
        problem = preflight([a for a in argv if a not in ("--multirun", "-m")], multirun=len(flags) > 0)
        if problem:
            print(f"dpnlab: error: {problem}", file=sys.stderr)
            return 2
    flags = [a for a in argv if a in ("--multirun", "-m")]
    rest = [a for a in argv if a not in ("--multirun", "-m")]
    sys.argv = [f"dpnlab {job_name}", *flags, f"hydra.job.name={job_name}", *rest]
    SweepSummary.sweep_dir = None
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
        return 2 if code == 1 and not _job_started else code
    except ValueError as err:  # Hydra's own argument checks (e.g. --cfg with --multirun)
        if _job_started:
            raise
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "train":
        return _run_hydra(train_app, rest, "train")
    if cmd == "sweep":
        SweepSummary.failed = 0
        code = _run_hydra(train_app, ["--multirun", *rest], "sweep")
        return code or (1 if SweepSummary.failed else 0)
    if cmd == "demo":   # `mode=human` and `out=FILE` are short for demo.mode / demo.out
        rest = [f"demo.{a}" if a.split("=", 1)[0] in ("mode", "out") else a for a in rest]
        return _run_hydra(demo_app, rest, "demo")
    if cmd == "ui":
        return ui(rest)
    print(f"dpnlab: error: unknown command {cmd!r}\n\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    # `python -m dpnlab.cli`: run the imported module's main, not this __main__ copy, so that
    # the state Hydra's callback sets on dpnlab.cli.SweepSummary is the state main() reads
    from dpnlab.cli import main as _main
    sys.exit(_main())
