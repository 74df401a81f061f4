"""A group job (``seeds=[...]``): its files, its seeds' configs, its resume.

The training itself is :func:`dpnlab.jobs.tracked_run.train_members` over the seeds (one
:class:`dpnlab.seeds.group.Group`), the path a single run takes too; this module lays the job out
on disk — ``group.json``, one ``seed<s>/`` per seed with what a single run's dir holds, the
job's ``summary.json`` for the sweep table — and turns ``resume=<group dir>`` into each unfinished seed's checkpoint.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from dpnlab.config import Config
from dpnlab.errors import ConfigError, NoSpace
from dpnlab.jobs.ending import run_dir_lock
from dpnlab.jobs.job_info import output_dir
from dpnlab.jobs.resume import resolve_resume
from dpnlab.jobs.tracked_run import train_members, write_summary
from dpnlab.rundir import CHECKPOINT, GROUP, JOB, LOCK, SUMMARY, seed_dir_name
from dpnlab.store.held_stops import store_call
from dpnlab.store.lookup import find_run
from dpnlab.store.tracking import Tracker, open_store


def seed_config(cfg: Config, seed: int) -> Config:
    """One seed of a group: the group's config with ``seed`` set and ``seeds`` unset, so that its
    checkpoint and MLflow params are those of an ordinary single run (``resume=`` of one seed works)."""
    c = copy.deepcopy(cfg)
    c.seed, c.seeds = int(seed), None
    return c


def train_group(cfg: Config, out_dir: Path | None = None,
                resume_states: dict[int, dict] | None = None) -> list[dict[str, Any]]:
    """``seeds=[...]``: the seeds trained together (:class:`dpnlab.seeds.group.Group`), each its own run.

    Layout: ``<job dir>/group.json`` and one ``<job dir>/seed<s>/`` per seed holding what a
    single run's dir holds (checkpoint.pt, job.json, summary.json, rollout.png). The MLflow runs
    carry the tags ``group`` (an id), ``group_seeds`` and ``group_dir``. With ``resume_states``
    (seed → checkpoint) only those seeds run, continuing where their checkpoints left them.
    Returns the summaries of every seed of the group (those not run read from their dirs).
    """
    out_dir = Path(out_dir or output_dir())
    out_dir.mkdir(parents=True, exist_ok=True)
    meta_path = out_dir / GROUP
    new_group = not meta_path.is_file()
    meta = {"group": uuid.uuid4().hex[:12], "seeds": list(cfg.seeds), "dirs": [seed_dir_name(s) for s in cfg.seeds]} \
        if new_group else json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps(meta, indent=1))
    todo = sorted(resume_states) if resume_states is not None else list(cfg.seeds)
    specs = [(seed_config(cfg, s), out_dir / seed_dir_name(s), (resume_states or {}).get(s)) for s in todo]
    tags = {"group": meta["group"], "group_seeds": ",".join(map(str, meta["seeds"])),
            "group_dir": str(out_dir.resolve())}
    try:
        with contextlib.ExitStack() as locks:
            for _, d, _ in specs:
                d.mkdir(parents=True, exist_ok=True)
                locks.enter_context(run_dir_lock(d))
            try:
                if specs:
                    for m in train_members(cfg, specs, group_tags=tags):
                        write_summary(m)
            except (KeyboardInterrupt, NoSpace) as err:
                err.out_dir = out_dir          # the resume hint names the group
                raise
    except BaseException:
        _discard_unstarted(out_dir, meta, new_group)
        raise
    return group_summary(out_dir, cfg)


def _discard_unstarted(out_dir: Path, meta: dict, new_group: bool) -> None:
    """The job stopped before some seeds had a run (bad input found by the job, a stop during
    start-up): their ``seed<s>/`` dirs hold nothing but the lock file; remove them, and a
    ``group.json`` this job wrote when no seed of it was started, as a single run leaves
    nothing (its Hydra dir then goes too: :func:`dpnlab.jobs.ending.discard_own_dir`)."""
    for d in meta["dirs"]:
        seed_dir = out_dir / d
        if seed_dir.is_dir() and {p.name for p in seed_dir.iterdir()} <= {LOCK}:
            shutil.rmtree(seed_dir, ignore_errors=True)
    if new_group and not any((out_dir / d).exists() for d in meta["dirs"]):
        (out_dir / GROUP).unlink(missing_ok=True)


def group_summary(out_dir: Path, cfg: Config) -> list[dict[str, Any]]:
    """Every seed's summary (from its dir) and the job's own ``summary.json`` for the sweep table:
    status ``finished`` when every seed finished, else ``diverged``/``failed`` naming the seeds."""
    meta = json.loads((out_dir / GROUP).read_text())
    rows = []
    for s, d in zip(meta["seeds"], meta["dirs"]):
        try:
            rows.append(json.loads((out_dir / d / SUMMARY).read_text()))
        except (OSError, ValueError):
            rows.append({"status": "failed", "seed": s, "error": "no summary (the seed did not end)"})
    bad = [r for r in rows if r.get("status") != "finished"]
    ok = [r for r in rows if r.get("status") == "finished"]
    job = {"status": "finished" if not bad else ("diverged" if all(r["status"] == "diverged" for r in bad)
                                                 else "failed"),
           "algo": cfg.algo.name, "task": cfg.task.name, "eta": cfg.eta, "seed": ",".join(map(str, meta["seeds"])),
           "seeds": meta["seeds"], "group": meta["group"],
           "train/avg_reward": float(np.mean([r["train/avg_reward"] for r in ok])) if ok else math.nan,
           "eval/avg_reward": float(np.mean([r["eval/avg_reward"] for r in ok])) if ok else math.nan,
           "run_ids": [r.get("run_id") for r in rows], "out_dir": str(out_dir)}
    if bad:
        job["error"] = "; ".join(f"seed {r.get('seed')}: {r.get('status')} {r.get('error', '')}".strip() for r in bad)
    (out_dir / SUMMARY).write_text(json.dumps(job, indent=1, default=str))
    return rows


def resolve_group_resume(cfg: Config, explicit: list[str]) -> tuple[Config, dict[int, dict | None]] | None:
    """``resume=<group dir>`` (a dir with ``group.json``): the group's config and what each
    seed that has not finished continues from: its checkpoint (each checked as
    :func:`resolve_resume` checks one run), or None for a seed stopped during start-up before
    its first checkpoint (it starts afresh). A seed that ended diverged stays ended (it would
    diverge again): said on stdout. ``seeds=``/``seed=`` on the command line are errors: the
    seeds are the group's. None when ``resume`` names no group (one run)."""
    path = Path(str(cfg.resume))
    if not (path.is_dir() and (path / GROUP).is_file()):
        return None
    meta = json.loads((path / GROUP).read_text())
    given = {item.lstrip("+~").split("=", 1)[0] for item in explicit}
    if "seeds" in given and list(cfg.seeds or []) != list(meta["seeds"]):
        raise ConfigError(f"resume: seeds={list(cfg.seeds) if cfg.seeds else cfg.seeds} contradicts the group's "
                          f"seeds={meta['seeds']} ({path}); resume={path}/seed<s> continues one seed alone")
    if "seed" in given:
        raise ConfigError(f"resume: seed={cfg.seed} with a group ({path}, seeds={meta['seeds']}): the group resumes "
                          f"all its seeds; resume={path}/seed<s> continues one seed alone")
    states: dict[int, dict | None] = {}
    group_cfg = None
    for seed, d in zip(meta["seeds"], meta["dirs"]):
        if not (path / d / CHECKPOINT).is_file():
            states[int(seed)] = None         # stopped before its first checkpoint: starts afresh
            continue
        one = copy.deepcopy(cfg)
        one.resume = str(path / d)
        old, state = resolve_resume(one, explicit, group=True)
        group_cfg = group_cfg or old
        status, tags = _run_end(old, state["run_id"])
        if int(state["loop"]["iteration"]) >= old.iterations and status == "FINISHED":
            continue
        if tags.get("status") == "diverged" or _seed_status(path / d) == "diverged":
            _keep_diverged(path / d, int(seed), state, tags)
            continue
        states[int(seed)] = state
    if group_cfg is None:
        raise ConfigError(f"resume: group {path} has no checkpoint: it was stopped before any seed's first "
                          "one; start it again")
    for seed in [s for s, st in states.items() if st is None]:
        _end_orphan(path / seed_dir_name(seed))
    group_cfg = copy.deepcopy(group_cfg)
    group_cfg.seeds, group_cfg.seed, group_cfg.resume = list(meta["seeds"]), int(meta["seeds"][0]), cfg.resume
    return group_cfg, states


def _run_end(cfg: Config, run_id: str) -> tuple[str | None, dict[str, str]]:
    """The run's status and tags in its store ((None, {}) when they cannot be read)."""
    try:
        with store_call():
            run = open_store(cfg.tracking.uri).get_run(run_id)
        return run.info.status, dict(run.data.tags)
    except Exception:
        return None, {}


def _seed_status(seed_dir: Path) -> str | None:
    try:
        return json.loads((seed_dir / SUMMARY).read_text()).get("status")
    except (OSError, ValueError, AttributeError):
        return None


def _keep_diverged(seed_dir: Path, seed: int, state: dict, tags: dict[str, str]) -> None:
    """A seed that ended diverged is not resumed: say so; give it its summary (a kill after its
    divergence, before the group's end, left it none)."""
    reason = tags.get("diverged", "")
    at = tags.get("diverged_iteration", "?")
    why = f": {reason}" if reason else ""
    print(f"seed {seed} ended diverged at iteration {at} (MLflow run {state['run_id']}{why}): not resumed, "
          "it stays ended")
    if _seed_status(seed_dir) != "diverged":
        (seed_dir / SUMMARY).write_text(json.dumps(
            {"status": "diverged", "seed": seed, "run_id": state["run_id"], "out_dir": str(seed_dir),
             "error": f"diverged at iteration {at}: {reason}".rstrip(": ")}, indent=1))


def _end_orphan(seed_dir: Path) -> None:
    """A seed whose MLflow run was created but which has no checkpoint (``kill -9`` between the
    two) starts afresh in a new run: the old one is ended KILLED, not left RUNNING."""
    try:
        job = json.loads((seed_dir / JOB).read_text())
    except (OSError, ValueError):
        return
    try:
        t = Tracker(job["tracking_uri"], "unused")
        t.run_id = job.get("run_id") or find_run(job["tracking_uri"], seed_dir)   # killed before job.json had it
        if t.run_id is not None and t.status() == "RUNNING":
            t.set_tags({"status": "killed", "ended_in": "start", "restarted": "resume= started the seed afresh "
                        "(no checkpoint)"})
            t.finish("KILLED")
    except Exception:   # the resume matters more than the old run's mark
        pass
    (seed_dir / JOB).unlink(missing_ok=True)


def group_result(group_dir: Path, rows: list[dict]) -> dict[str, Any]:
    """The job's summary of a group (its summary.json) with every seed's row, for the tables."""
    job = json.loads((group_dir / SUMMARY).read_text())
    first = next((r for r in rows if "tracking_uri" in r), {})
    return job | {"group_rows": rows, "tracking_uri": first.get("tracking_uri", ""),
                  "experiment": first.get("experiment", "")}


