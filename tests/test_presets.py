"""Every committed preset starts: each ``conf/experiment/*.yaml`` runs as
``dpnlab sweep experiment=<preset>`` for one iteration at a tiny budget, under its own launcher
(joblib where it names joblib) and with its own ``seeds``, its grid cut to one or two values.

A preset that cannot start never lands again: e.g. the cloth seed groups under joblib, whose
loky workers died with ``EnvWorkerError: env 0: its worker process died`` (``dpnlab sweep
experiment=fig11_tshirt_cpu line=random,supervised iterations=1``). Slow (a few minutes: the cloth
presets spawn one MuJoCo worker per seed): ``make test-slow`` or ``pytest -m slow tests/test_presets.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from conftest import REPO, cli_env, dpnlab_command

PRESETS = sorted(p.stem for p in (REPO / "conf" / "experiment").glob("*.yaml"))

#: a budget of seconds per job, whatever the preset's: one iteration of one short episode, one
#: epoch of one target update on a memory of two minibatches, four demonstrations (init=demo)
TINY = ["iterations=1", "learn.episodes=1", "learn.steps=3", "learn.memory=8", "learn.batch_size=4",
        "learn.epochs=1", "learn.target_updates=1", "learn.demo_samples=4", "learn.init_updates=1",
        "learn.eval_episodes=1", "threads=1"]
#: grid values to keep where the first ones are not the cheapest: a figure's `line` sweep keeps
#: the two lines without a value function (random, supervised: the lines a preset once failed to start)
PICK = {"line": "random,supervised"}
N_TRIALS = 2   # tune_eta (Optuna): trials instead of a grid


def _chain(name: str) -> list[dict]:
    """The preset's yaml and those it extends (``defaults: - fig5_cpu``), the preset's own first."""
    out, todo = [], [name]
    while todo:
        text = yaml.safe_load((REPO / "conf" / "experiment" / f"{todo.pop()}.yaml").read_text()) or {}
        out.append(text)
        todo += [d for d in text.get("defaults") or [] if isinstance(d, str) and d != "_self_"]
    return out


def _first(chain: list[dict], get) -> object:
    return next((v for v in map(get, chain) if v is not None), None)


def preset_facts(name: str) -> dict:
    """What the preset sets that the test keeps: its grid, launcher, sweeper and seeds."""
    chain = _chain(name)
    overrides = [d for t in chain for d in t.get("defaults") or [] if isinstance(d, dict)]
    params: dict = {}
    for t in reversed(chain):   # the base's grid, then the preset's keys over it (as Hydra merges)
        params |= ((t.get("hydra") or {}).get("sweeper") or {}).get("params") or {}
    return {"params": params, "seeds": _first(chain, lambda t: t.get("seeds")),
            "joblib": any(d.get("override /hydra/launcher") == "joblib" for d in overrides),
            "optuna": any(d.get("override /hydra/sweeper") == "optuna" for d in overrides)}


def preset_grid(name: str) -> tuple[list[str], int]:
    """The preset's own sweep cut down (the first swept key to two values, the others to one,
    :data:`PICK` where given), as command-line sweeps (``line=random,supervised``: what a user
    types; Hydra's basic sweeper lets them replace the preset's grid key by key), and the number
    of jobs that makes."""
    facts = preset_facts(name)
    if facts["optuna"]:
        return [f"hydra.sweeper.n_trials={N_TRIALS}"], N_TRIALS
    out, jobs = [], 1
    for k, (key, values) in enumerate(facts["params"].items()):
        values = [v.strip() for v in str(values).split(",")]
        keep = PICK[key].split(",") if key in PICK else values[: 2 if k == 0 else 1]
        out.append(f"{key}={','.join(keep)}")   # the command line's sweep replaces the preset's (Hydra)
        jobs *= len(keep)
    return out, jobs


@pytest.mark.slow
@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_starts_under_its_own_launcher(tmp_path: Path, preset: str):
    grid, jobs = preset_grid(preset)
    env = cli_env() | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env["PYOPENGL_PLATFORM"] = os.environ.get("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
    args = ["sweep", f"experiment={preset}", *grid, *TINY]
    t0 = time.monotonic()
    p = subprocess.run([*dpnlab_command(), *args], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=900)
    print(f"$ dpnlab {' '.join(args)}  -> {p.returncode} in {time.monotonic() - t0:.0f} s")
    out = p.stdout + p.stderr
    assert p.returncode == 0, out[-4000:]
    assert "Traceback" not in out, out[-4000:]
    (sweep,) = list((tmp_path / "runs" / "sweeps").glob("*/*"))
    table = json.loads((sweep / "sweep_table.json").read_text())
    assert len(table) == jobs and {r["status"] for r in table} == {"finished"}, table
    job = next(sweep.glob("0-*"))
    launcher = yaml.safe_load((job / ".hydra" / "hydra.yaml").read_text())["hydra"]["launcher"]["_target_"]
    facts = preset_facts(preset)
    assert launcher.endswith("JoblibLauncher" if facts["joblib"] else "BasicLauncher"), launcher
    config = yaml.safe_load((job / ".hydra" / "config.yaml").read_text())
    assert config["seeds"] == facts["seeds"]   # the preset's seeds: a group per job
    if facts["seeds"] is not None:
        assert {r["seed"] for r in table} == {",".join(map(str, facts["seeds"]))}
