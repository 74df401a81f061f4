"""The task's env and what it runs on: :func:`make_env` (bad task parameters as ConfigError
lines), the episode seeds derived from (seed, stream, episode number), the torch device.

Below the agents and the loop: the loop, the group's env stepper, the preflight checks and the
rollout command all build their envs here.
"""

from __future__ import annotations

import dpnlab_tasks  # noqa: F401  (registers the gymnasium ids)
import gymnasium as gym
import numpy as np
import torch

from dpnlab.config import Config
from dpnlab.errors import ConfigError


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device: {name!r} requested but CUDA is not available (use device=auto or cpu)")
    return dev


def make_env(cfg: Config, render_mode: str | None = None) -> gym.Env:
    """The task's env, truncated after T steps; bad task parameters become ConfigError lines."""
    try:
        return gym.make(cfg.task.env_id, max_episode_steps=cfg.learn.steps, render_mode=render_mode,
                        disable_env_checker=True, **cfg.task.kwargs)
    except (ValueError, TypeError) as err:
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(msg if msg.startswith("task.") else f"task.{msg}") from None


def episode_seed(seed: int, stream: int, episode: int) -> int:
    return int(np.random.SeedSequence([seed, stream, episode]).generate_state(1)[0])
