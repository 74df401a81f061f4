"""Every committed preset starts: each ``conf/experiment/*.yaml`` runs as
``dpnlab sweep experiment=<preset>`` (and each debug, hparams_search and budget config as
``debug=<x>``, ``hparams_search=<x>``, ``experiment=<preset> budget=<b>``) for one iteration at a
tiny budget, under its own launcher (joblib where it names joblib) and with its own ``seeds``,
its grid cut to one or two values.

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

#: every committed preset as a command line names it (``experiment=<x>``, the aliases among them),
#: and the configs of the other groups that are started alone (conf/debug/, conf/hparams_search/)
#: or scale a preset (``budget=cpu``, conf/budget/<preset>/cpu.yaml)
PRESETS = [f"experiment={p.stem}" for p in sorted((REPO / "conf" / "experiment").glob("*.yaml"))] + \
    [f"{g}={p.stem}" for g in ("debug", "hparams_search") for p in sorted((REPO / "conf" / g).glob("*.yaml"))] + \
    [f"experiment={p.parent.name} budget={p.stem}" for p in sorted((REPO / "conf" / "budget").glob("*/*.yaml"))]

#: a budget of seconds per job, whatever the preset's: one iteration of one short episode, one
#: epoch of one target update on a memory of two minibatches, four demonstrations (init=demo)
TINY = ["iterations=1", "learn.episodes=1", "learn.steps=3", "learn.memory=8", "learn.batch_size=4",
        "learn.epochs=1", "learn.target_updates=1", "learn.demo_samples=4", "learn.init_updates=1",
        "learn.eval_episodes=1", "threads=1"]
#: grid values to keep where the first ones are not the cheapest: a figure's `line` sweep keeps
#: the two lines without a value function (random, supervised: the lines a preset once failed to start)
PICK = {"line": "random,supervised"}
N_TRIALS = 2   # tune_eta (Optuna): trials instead of a grid


def preset_facts(preset: str) -> dict:
    """What the preset sets that the test keeps: its grid, launcher, sweeper and seeds, read off
    the config Hydra composes for it (aliases, budgets and the presets they extend included)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module="dpnlab_conf", version_base=None):
            cfg = compose("config", overrides=preset.split(), return_hydra_config=True)
    finally:
        GlobalHydra.instance().clear()
    choices = cfg.hydra.runtime.choices
    params = cfg.hydra.sweeper.get("params")
    return {"params": {} if params is None else OmegaConf.to_container(params),
            "seeds": cfg.get("seeds") and list(cfg.seeds),
            "joblib": choices["hydra/launcher"] == "joblib", "optuna": choices["hydra/sweeper"] == "optuna"}


def preset_grid(preset: str) -> tuple[list[str], int]:
    """The preset's own sweep cut down (the first swept key to two values, the others to one,
    :data:`PICK` where given), as command-line sweeps (``line=random,supervised``: what a user
    types; Hydra's basic sweeper lets them replace the preset's grid key by key), and the number
    of jobs that makes."""
    facts = preset_facts(preset)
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
@pytest.mark.parametrize("preset", PRESETS, ids=[p.replace(" ", "+") for p in PRESETS])
def test_every_preset_starts_under_its_own_launcher(tmp_path: Path, preset: str):
    grid, jobs = preset_grid(preset)
    env = cli_env() | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env["PYOPENGL_PLATFORM"] = os.environ.get("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
    args = ["sweep", *preset.split(), *grid, *TINY]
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


def test_each_preset_says_which_reading_of_algorithm_1_it_runs():
    """Both readings of Algorithm 1 stay selectable, so a preset says which it runs: per
    episode (the text's; the DPP family's default) or per iteration (Table 1's N), matching its
    lines. A preset built on another one (or an alias) inherits the reading of that one."""
    conf = Path(__file__).resolve().parents[1] / "conf" / "experiment"
    presets = {p.stem for p in conf.glob("*.yaml")}
    for path in sorted(conf.glob("*.yaml")):
        text = path.read_text()
        defaults = text.split("defaults:", 1)[1] if "defaults:" in text else ""
        built_on = [f"- {name}\n" for name in presets] + ["- /debug/", "- /hparams_search/"]
        if any(b in defaults for b in built_on):
            continue
        stated = [line for line in text.splitlines() if line.startswith("# Algorithm 1 reading: ")]
        assert len(stated) == 1, f"{path.name}: no '# Algorithm 1 reading: per episode|per iteration' line"
        runs_iteration = "_iteration" in defaults or "update_every: iteration" in text
        assert stated[0].startswith("# Algorithm 1 reading: per iteration" if runs_iteration
                                    else "# Algorithm 1 reading: per episode"), (path.name, stated[0])
