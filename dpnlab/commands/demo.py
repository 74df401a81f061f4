"""``dpnlab demo``: record demonstrations (scripted, or typed by a person) into a file."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from dpnlab.commands.common import JobState, fail
from dpnlab.config import ConfigError, validate
from dpnlab.demos import DemoError


def demo_entry(dcfg: DictConfig) -> None:
    """The ``@hydra.main`` function of ``demo``."""
    JobState.started = True
    from dpnlab import demos
    from dpnlab.loop import make_env
    from dpnlab.tracking import runs_root
    try:
        cfg = validate(dcfg)
        env = make_env(cfg, render_mode="rgb_array" if cfg.demo.mode == "human" else None)
    except ConfigError as err:
        fail(str(err))
    meta = demos.env_meta(env, cfg.task.env_id, cfg.task.kwargs)
    n = cfg.learn.demo_samples
    out = Path(cfg.demo.out) if cfg.demo.out else runs_root() / "demos" / f"{cfg.task.name}-{cfg.demo.mode}-L{n}.npz"
    chooser = demos.scripted_chooser if cfg.demo.mode == "scripted" else demos.human_chooser
    try:
        batch = demos.record(env, n, cfg.learn.steps, cfg.seed, chooser)
    except DemoError as err:
        fail(str(err))
    demos.save(out, batch, meta)
    print(f"{len(batch)} transitions, mean reward/step {float(batch.rewards.mean()):+.4f} -> {out}\n"
          f"  use them: dpnlab train task={cfg.task.name} init=demo init.demo_file={out}")
