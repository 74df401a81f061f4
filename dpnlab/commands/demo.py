"""``dpnlab demo``: record demonstrations (scripted, or typed by a person) into a file."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from dpnlab import demos
from dpnlab.config import validate_demo
from dpnlab.envs import make_env
from dpnlab.errors import ConfigError, DemoError
from dpnlab.jobs.ending import discard_own_dir
from dpnlab.jobs.job_info import JobState, fail
from dpnlab.store.tracking import runs_root


def demo_entry(dcfg: DictConfig) -> None:
    """The ``@hydra.main`` function of ``demo``.

    Everything a recording needs is checked before the first prompt (a person's typing must not
    be wasted on a bad ``out``); if saving still fails, the transitions go to a fallback file
    whose path is printed."""
    JobState.started = True
    try:
        cfg, demo = validate_demo(dcfg)
        n = cfg.learn.demo_samples
        if n < 1:
            raise ConfigError(f"learn.demo_samples: must be >= 1 to record demonstrations, got {n}")
        out = Path(demo.out) if demo.out else \
            runs_root() / "demos" / f"{cfg.task.name}-{demo.mode}-L{n}.npz"
        demos.check_out(out)
        env = make_env(cfg, render_mode="rgb_array" if demo.mode == "human" else None)
    except (ConfigError, DemoError) as err:
        discard_own_dir(False)
        fail(str(err))
    meta = demos.env_meta(env, cfg.task.env_id, cfg.task.kwargs)
    chooser = demos.scripted_chooser if demo.mode == "scripted" else demos.human_chooser
    try:
        batch = demos.record(env, n, cfg.learn.steps, cfg.seed, chooser)
    except DemoError as err:
        discard_own_dir(False)
        fail(str(err))
    try:
        saved, why = demos.save_or_fallback(out, batch, meta, runs_root() / "demos")
    except DemoError as err:
        fail(str(err), code=1)
    if why is not None:
        fail(f"demo.out {out}: could not be written ({why}); the {len(batch)} transitions are saved in {saved}",
             code=1)
    print(f"{len(batch)} transitions, mean reward/step {float(batch.rewards.mean()):+.4f} -> {saved}\n"
          f"  use them: dpnlab train task={cfg.task.name} init=demo init.demo_file={saved}")
