"""A group job (``seeds=[...]``): its files, its seeds' configs, its resume.

The training itself is :func:`dpnlab.commands.train._train` over the seeds (one
:class:`dpnlab.group.Group`); this module lays the job out on disk — ``group.json``, one
``seed<s>/`` per seed with what a single run's dir holds, the job's ``summary.json`` for the
sweep table — and turns ``resume=<group dir>`` into each unfinished seed's checkpoint.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dpnlab.commands.common import SUMMARY, output_dir
from dpnlab.commands.guard import run_dir_lock
from dpnlab.commands.train import _mlflow_status, _train, resolve_resume
from dpnlab.config import Config

GROUP = "group.json"   # in a group job's dir: {"group", "seeds", "dirs"}; each seed's run lives in seed<s>/


def seed_config(cfg: Config, seed: int) -> Config:
    """One seed of a group: the group's config with ``seed`` set and ``seeds`` unset, so that its
    checkpoint and MLflow params are those of an ordinary single run (``resume=`` of one seed works)."""
    c = copy.deepcopy(cfg)
    c.seed, c.seeds = int(seed), None
    return c


def train_group(cfg: Config, out_dir: Path | None = None,
                resume_states: dict[int, dict] | None = None) -> list[dict[str, Any]]:
    """``seeds=[...]``: the seeds trained together (:class:`dpnlab.group.Group`), each its own run.

    Layout: ``<job dir>/group.json`` and one ``<job dir>/seed<s>/`` per seed holding what a
    single run's dir holds (checkpoint.pt, job.json, summary.json, rollout.png). The MLflow runs
    carry the tags ``group`` (an id), ``group_seeds`` and ``group_dir``. With ``resume_states``
    (seed → checkpoint) only those seeds run, continuing where their checkpoints left them.
    Returns the summaries of every seed of the group (those not run read from their dirs).
    """
    import contextlib
    import uuid
    out_dir = Path(out_dir or output_dir())
    out_dir.mkdir(parents=True, exist_ok=True)
    meta_path = out_dir / GROUP
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {
        "group": uuid.uuid4().hex[:12], "seeds": list(cfg.seeds), "dirs": [f"seed{s}" for s in cfg.seeds]}
    meta_path.write_text(json.dumps(meta, indent=1))
    todo = sorted(resume_states) if resume_states is not None else list(cfg.seeds)
    specs = [(seed_config(cfg, s), out_dir / f"seed{s}", (resume_states or {}).get(s)) for s in todo]
    tags = {"group": meta["group"], "group_seeds": ",".join(map(str, meta["seeds"])),
            "group_dir": str(out_dir.resolve())}
    with contextlib.ExitStack() as locks:
        for _, d, _ in specs:
            d.mkdir(parents=True, exist_ok=True)
            locks.enter_context(run_dir_lock(d))
        try:
            if specs:
                _train(cfg, specs, single=False, group_tags=tags)
        except KeyboardInterrupt as err:
            err.out_dir = out_dir          # the resume hint names the group
            raise
    return group_summary(out_dir, cfg)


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


def resolve_group_resume(cfg: Config, explicit: list[str]) -> tuple[Config, dict[int, dict]] | None:
    """``resume=<group dir>`` (a dir with ``group.json``): the group's config and the checkpoint
    of every seed that has not finished (each checked as :func:`resolve_resume` checks one run).
    None when ``resume`` names no group (a run dir, a checkpoint, an MLflow run id: one run)."""
    path = Path(str(cfg.resume))
    if not (path.is_dir() and (path / GROUP).is_file()):
        return None
    meta = json.loads((path / GROUP).read_text())
    states: dict[int, dict] = {}
    group_cfg = None
    for seed, d in zip(meta["seeds"], meta["dirs"]):
        one = copy.deepcopy(cfg)
        one.resume = str(path / d)
        old, state = resolve_resume(one, explicit, group=True)
        group_cfg = group_cfg or old
        if int(state["loop"]["iteration"]) >= old.iterations and _mlflow_status(old, state["run_id"]) == "FINISHED":
            continue
        states[int(seed)] = state
    group_cfg = copy.deepcopy(group_cfg)
    group_cfg.seeds, group_cfg.seed, group_cfg.resume = list(meta["seeds"]), int(meta["seeds"][0]), cfg.resume
    return group_cfg, states


def group_result(group_dir: Path, rows: list[dict]) -> dict[str, Any]:
    """The job's summary of a group (its summary.json) with every seed's row, for the tables."""
    job = json.loads((group_dir / SUMMARY).read_text())
    first = next((r for r in rows if "tracking_uri" in r), {})
    return job | {"group_rows": rows, "tracking_uri": first.get("tracking_uri", ""),
                  "experiment": first.get("experiment", "")}


