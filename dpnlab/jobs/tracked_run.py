"""The phases of tracked runs — start, initialisation, iterations, artifacts — for S >= 1
seeds trained together: a single run is a group of one (``dpnlab train``), ``seeds=[...]`` a
group of S (:mod:`dpnlab.jobs.group_job`). :func:`train_members` is the one train path.

Each seed is a :class:`Member`: its :class:`dpnlab.seed_run.Run`, its MLflow run (a
:class:`dpnlab.store.tracking.Tracker`), its output dir with its checkpoint, and its own guard
(:func:`dpnlab.jobs.ending.ended_run`), so every seed's MLflow run ends with its own true
status. A seed that diverges ends alone (FAILED, tagged ``diverged`` as a single run is) while
the others go on; Ctrl-C/SIGTERM or an error ends every open one (KILLED/FAILED). The caller
decides what a divergence means for the job: a single run's command raises it
(:func:`dpnlab.commands.train.train`), a group's writes it into the seed's summary.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import OmegaConf

from dpnlab import console
from dpnlab.config import Config, to_flat_params
from dpnlab.errors import ConfigError, Diverged, NoSpace, free_bytes, no_space_left
from dpnlab.jobs.ending import Phase, deferred_signals, ended_run
from dpnlab.jobs.job_info import hydra_tags
from dpnlab.pictures.strips import run_title, save_strip
from dpnlab.rundir import CHECKPOINT, HYDRA, JOB, PARTIAL, ROLLOUT_STRIP, SUMMARY, atomic_path
from dpnlab.seed_run import Run
from dpnlab.seeds.group import Group
from dpnlab.store.tracking import Tracker, git_commit, runs_root

log = logging.getLogger("dpnlab")
BUDGET_TAG = "dpnlab.iterations"   # the run's budget I now: params.iterations stays what it started with


@dataclass
class Member:
    """One seed of a job: its run, its store entry, its dir, its guard."""

    run: Run
    tracker: Tracker
    out_dir: Path
    resume_state: dict | None = None
    phase: Phase = field(default_factory=Phase)
    guard: object | None = None          # the entered ended_run context
    diverged: Exception | None = None    # set when the seed ended FAILED by divergence
    started: float = field(default_factory=time.time)

    @property
    def seed(self) -> int:
        return self.run.cfg.seed

    def end(self, exc: BaseException | None = None) -> None:
        """Leave this member's guard (FINISHED, or with ``exc``: FAILED/KILLED); once."""
        guard, self.guard = self.guard, None
        if guard is not None:
            guard.__exit__(type(exc) if exc else None, exc, exc.__traceback__ if exc else None)


def train_members(cfg: Config, specs: Sequence[tuple[Config, Path, dict | None]],
                  group_tags: dict[str, str] | None = None) -> list[Member]:
    """The one train path: the seeds of ``specs`` (config, output dir, checkpoint or None; one
    spec is a single run) built, then driven together through start / initialise / iterate /
    upload (:func:`run_phases`), each ending with its own status. ``cfg`` is the job's config
    (a group's has ``seeds``). Returns the members; a seed's divergence is its ``diverged``."""
    runs = [Run(c, _runs_root(d, st, runs_root())) for c, d, st in specs]   # env, demos, agent: ConfigError/DemoError
    members = [Member(run, _tracker(c), d, st) for run, (c, d, st) in zip(runs, specs)]
    with guarded(members):          # from here on each run ends FINISHED, FAILED or KILLED
        run_phases(cfg, members, group_tags)
    return members


def _tracker(cfg: Config) -> Tracker:
    """The run's store entry; a store that cannot be opened is one line, before any run exists."""
    try:
        return Tracker(cfg.tracking.uri, cfg.tracking.experiment or cfg.task.experiment, cfg.tracking.artifacts)
    except ConfigError:
        raise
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


def write_summary(m: Member) -> dict:
    """The member's ``summary.json`` (finished or diverged), written into its dir and returned."""
    run, tracker, cfg = m.run, m.tracker, m.run.cfg
    last = run.state.history[-1] if run.state.history else {}
    summary = {"status": "diverged" if m.diverged else "finished", "algo": cfg.algo.name, "task": cfg.task.name,
               "eta": cfg.eta, "seed": cfg.seed, "samples": run.state.samples,
               "train/avg_reward": last.get("train/avg_reward", math.nan),
               "eval/avg_reward": last.get("eval/avg_reward", math.nan), "best eval": run.state.best_eval,
               "minutes": (time.time() - m.started) / 60, "run_id": tracker.run_id, "tracking_uri": tracker.uri,
               "experiment": tracker.experiment_name, "out_dir": str(m.out_dir)}
    if m.diverged:
        summary["error"] = str(m.diverged)
    (m.out_dir / SUMMARY).write_text(json.dumps(summary, indent=1))
    return summary


@contextmanager
def guarded(members: Sequence[Member]) -> Iterator[None]:
    """Every member inside its own :func:`ended_run`; an exception ends all that are still open."""
    for m in members:
        m.guard = ended_run(m.tracker, m.out_dir, m.phase)
        m.guard.__enter__()
    try:
        yield
    except BaseException as exc:
        for m in members:
            m.end(exc)
        raise
    for m in members:
        m.end()


def run_phases(cfg: Config, members: Sequence[Member], group_tags: dict[str, str] | None = None) -> None:
    """Start (or continue) each member's MLflow run, initialise, iterate, upload."""
    for m in members:
        _start(m.run.cfg, m, group_tags or {})
    # after the checkpoints are loaded: it imports their state
    group = Group([m.run for m in members], precision=members[0].run.precision)
    try:
        for i, m in enumerate(members):
            if m.run.state.iteration >= m.run.cfg.iterations:
                group.alive[i] = False          # a resumed group whose seed had finished its iterations
        _initialise(members, group, cfg)
        first = min((m.run.state.iteration for m, on in zip(members, group.alive) if on), default=cfg.iterations)
        title = f"{cfg.task.name} {cfg.algo.name} η={cfg.eta:g} " + (
            f"seeds={[m.seed for m in members]}" if cfg.seeds else f"seed={members[0].seed}")
        with console.RunProgress(cfg.iterations, cfg.learn.episodes, title) as bars:
            progress = _Phases(bars, members, cfg.learn.episodes)
            bars.start(first)
            while any(group.alive):
                _set_phase(members, group, "iteration")
                outcomes = group.iteration(progress)
                group.export_state()
                for i, out in outcomes.items():
                    m = members[i]
                    if isinstance(out, Diverged):
                        m.phase(diverged_in(out))
                        _diverged(m, out, cfg)
                        continue
                    try:
                        # checkpoint first, then metrics: a kill in between is repaired on resume
                        m.phase("checkpoint")
                        save_checkpoint(m)
                        m.phase("metrics")
                        # with the per-target-update diagnostics (dpnlab.diagnostics) in one request
                        m.tracker.log_metrics(out, step=m.run.state.samples, series=m.run.update_metrics())
                    except Diverged as err:     # this seed alone: the others go on
                        err.iteration = err.iteration or m.run.state.iteration
                        group.drop(i)
                        _diverged(m, err, cfg)
                        continue
                    bars.iteration(m.run.state.iteration - 1, m.run.state.samples, out,
                                   label=f"seed={m.seed}" if cfg.seeds else None)
                    if m.run.state.iteration >= m.run.cfg.iterations:
                        group.alive[i] = False
    finally:
        group.close()
    for m in members:
        if m.diverged is None:
            m.phase("artifacts")
            log_artifacts(m.tracker, m.run, m.out_dir)
            m.end()


def _set_phase(members: Sequence[Member], group, name: str) -> None:
    for m, on in zip(members, group.alive):
        if on:
            m.phase(name)


class _Phases:
    """The progress hooks the group calls: the bars, and every live member's phase (after an
    iteration's last training episode only its greedy evaluation is left)."""

    def __init__(self, bars, members: Sequence[Member], episodes: int):
        self._bars, self._members, self._episodes = bars, members, episodes

    def episode(self, index: int, avg_reward: float) -> None:
        self._bars.episode(index, avg_reward)
        if index + 1 >= self._episodes:
            for m in self._members:
                if m.guard is not None:
                    m.phase("evaluation")


def diverged_in(err: Exception) -> str:
    """The phase a divergence reported at an iteration's end happened in, for ``ended_in``:
    the group's own word (``err.phase``) where it gives one, else read from where the reason
    comes from (UpdatePNetwork, acting / DQN's per-step update, the iteration's metrics)."""
    phase = getattr(err, "phase", None)
    if phase:
        return str(phase)
    reason = str(getattr(err, "reason", err))
    if "UpdatePNetwork" in reason:
        return "update"
    if "while acting" in reason or "gradient step" in reason:
        return "acting"
    return "metrics"    # dpnlab.metrics.check_divergence: the iteration's loss, Bellman error, outputs


def _diverged(m: Member, err: Exception, cfg: Config) -> None:
    """The seed ends FAILED (tagged diverged) at once; a group's others go on, and say so."""
    m.diverged = err
    if cfg.seeds:   # a single run's command reports its divergence itself (dpnlab.commands.train)
        where = "during demo initialisation" if err.iteration == 0 else f"at iteration {err.iteration}"
        print(f"dpnlab: seed {m.seed} diverged {where}: {err.reason} (its MLflow run {m.tracker.run_id} "
              "marked FAILED; the other seeds go on)", file=sys.stderr)
    m.end(err)


def _start(cfg: Config, m: Member, group_tags: dict[str, str]) -> None:
    """A new MLflow run of ``cfg`` (the member's: params, tags, job.json, the iteration-0
    checkpoint), or the resumed one. Temp files a kill left in the dir are removed first. A
    branch (``branch_tags`` in the state: :mod:`dpnlab.jobs.branch`) loads its checkpoint
    and is then a new run, tagged with its source."""
    run, tracker, state = m.run, m.tracker, m.resume_state
    branch = (state or {}).get("branch_tags")
    for stale in m.out_dir.glob(PARTIAL):   # a write cut by kill -9 (the dir is locked: ours)
        stale.unlink(missing_ok=True)
    if state is not None and not state.get("start"):
        m.phase("resume")
        try:
            run.load_checkpoint(state)
        except (RuntimeError, KeyError, ValueError, TypeError) as err:   # before the run is touched
            raise ConfigError(f"checkpoint {state['path']}: its network or memory does not match its config "
                              f"({str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__})"
                              ) from None
        if branch:
            state = None       # from here on a new run, at the checkpoint's counters
        else:
            tracker.attach(state["run_id"])
            tracker.log_missing(run.state.history)
            tracker.set_tags({BUDGET_TAG: str(cfg.iterations)})   # MLflow params are immutable: the budget now
            return
    c = cfg
    name = f"{c.algo.name}-eta{c.eta:g}-s{c.seed}" + (f"-branch{run.state.iteration}" if branch else "")
    tags = {"mlflow.source.git.commit": git_commit(), "git_commit": git_commit(), "algo": c.algo.name,
            "task": c.task.name, "init": c.init.name, "status": "running", BUDGET_TAG: str(c.iterations),
            "out_dir": str(m.out_dir.resolve()), **hydra_tags(), **group_tags, **(branch or {})}
    need_space(m.out_dir / CHECKPOINT, checkpoint_bytes(run))   # before the run exists: nothing to end
    # From its making to its first checkpoint a run has nothing to resume from: a stop waits for the
    # checkpoint; job.json (the config, then the run id) lets a resume after kill -9 start it again.
    with deferred_signals():
        _write_job(m, c, state.get("run_id") if state else None)
        if state is not None and state.get("run_id"):   # stopped before its first checkpoint: its own run again
            tracker.attach(state["run_id"])
            tracker.log_params(to_flat_params(c), only_missing=True)
            tracker.set_tags(tags)
        else:
            tracker.start(name, to_flat_params(c), tags)
        _write_job(m, c, tracker.run_id)
        save_checkpoint(m)   # iteration 0: resumable from here on


def _write_job(m: Member, cfg: Config, run_id: str | None) -> None:
    """``job.json`` (:data:`dpnlab.rundir.JOB`), written whole or not at all (by rename)."""
    job = {"run_id": run_id, "tracking_uri": m.tracker.uri, "runs_root": str(m.run.root),
           "config": OmegaConf.to_container(OmegaConf.structured(cfg))}
    with atomic_path(m.out_dir / JOB, suffix=".json.tmp") as part:
        part.write_text(json.dumps(job))


# ---------------------------------------------------------------------------------- disk space
SPACE_MARGIN = 8 * 2**20   # left free beside a checkpoint: the store's next writes (the run's end) need room


def checkpoint_bytes(run: Run) -> int:
    """About the bytes of the run's next checkpoint: its nets' and optimisers' tensors and the
    transitions in D (what :meth:`dpnlab.seed_run.Run.state_dict` saves, without copying it)."""
    def size(x) -> int:
        if isinstance(x, torch.Tensor):
            return x.nelement() * x.element_size()
        if isinstance(x, dict):
            return sum(size(v) for v in x.values())
        if isinstance(x, (list, tuple)):
            return sum(size(v) for v in x)
        return 0
    memory = run.memory
    n = len(memory)
    slots = sum(size(getattr(memory, k, None)[:n]) for k in ("obs", "next_obs", "actions", "rewards", "terminated")
                if isinstance(getattr(memory, k, None), torch.Tensor))
    return size(run.agent.state_dict()) + slots


def need_space(path: Path, need: int) -> None:
    """:class:`NoSpace` unless ``need`` bytes and :data:`SPACE_MARGIN` are free where ``path`` goes."""
    free = free_bytes(path.parent)
    if free is not None and free < need + SPACE_MARGIN:
        raise NoSpace(path, need + SPACE_MARGIN)


def save_checkpoint(m: Member) -> None:
    """The member's checkpoint, atomically (:meth:`dpnlab.seed_run.Run.save_checkpoint`), on a disk
    that has the room (checked first, so a full disk leaves the last checkpoint whole and room
    for the store to record the run's end); a write the disk ran out under is :class:`NoSpace`."""
    path, need = m.out_dir / CHECKPOINT, checkpoint_bytes(m.run)
    need_space(path, need)
    try:
        m.run.save_checkpoint(path, m.tracker.run_id)
    except Exception as err:
        free = free_bytes(m.out_dir)
        # torch's zip writer says "unexpected pos" where the disk filled under it
        if no_space_left(err) or (free is not None and free < need + SPACE_MARGIN):
            raise NoSpace(path, need + SPACE_MARGIN) from None
        raise


def _initialise(members: Sequence[Member], group: Group, cfg: Config) -> None:
    """Algorithm 2 for the members that have demonstrations and have not been initialised yet
    (again after a stop during it)."""
    todo = [i for i, m in enumerate(members) if group.alive[i] and m.run.demo_batch is not None
            and m.run.state.iteration == 0 and len(m.run.memory) == 0]
    if not todo:
        return
    for i in todo:
        members[i].phase("initialisation")
    diverged = group.initialise(todo)
    group.export_state()
    for i in todo:
        m = members[i]
        try:
            if i in diverged:
                raise diverged[i]
            save_checkpoint(m)
            init_metrics = {"init/loss": m.run.init_loss,   # the demonstrator's level: a reference line of the report
                            "demo/avg_reward": float(m.run.demo_batch.rewards.float().mean())}
            m.tracker.set_tags({"demo_source": str(m.run.demo_source)})
            init_metrics = {k: v for k, v in init_metrics.items() if not math.isnan(v)}
            if init_metrics:
                m.tracker.log_metrics(init_metrics, step=0)
        except Diverged as err:      # this seed alone
            err.iteration = 0
            group.drop(i)
            _diverged(m, err, cfg)


def log_artifacts(tracker, run, out_dir: Path) -> None:
    """The job's ``.hydra/``, the final checkpoint and the rollout strip, as the run's artifacts."""
    hydra_dir = out_dir / HYDRA
    if not hydra_dir.is_dir() and (out_dir.parent / HYDRA).is_dir():
        hydra_dir = out_dir.parent / HYDRA      # a seed of a group: the group job's config
    if hydra_dir.is_dir():
        tracker.log_artifact(hydra_dir, HYDRA)
    if run.cfg.tracking.checkpoint and (out_dir / CHECKPOINT).is_file():
        tracker.log_artifact(out_dir / CHECKPOINT, "checkpoints")
    try:
        frames = run.greedy_frames()
        strip = out_dir / ROLLOUT_STRIP
        save_strip(frames, strip, run_title(run.cfg, "greedy episode"))
        tracker.log_artifact(strip, "figures")
    except Exception as err:  # a figure must never fail a finished run
        log.warning("rollout strip not saved: %s", err)
