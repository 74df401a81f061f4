"""The task's env and what it runs on: :func:`make_env` (bad task parameters as ConfigError
lines), the episode seeds derived from (seed, stream, episode number), the torch device, and
the greedy episode that the training run's strip and the rollout command both show.

Below the agents and the loop: the loop, the group's env stepper, the preflight checks and the
rollout command all build their envs here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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


# ---------------------------------------------------------------------------- the greedy episode
@dataclass
class Episode:
    """One greedy episode: ``frames[k]`` is the picture after k steps (frames[0]: the reset),
    ``observations[k]`` what the agent saw before action ``actions[k]``, which paid ``rewards[k]``."""
    seed: int
    frames: list[np.ndarray] = field(default_factory=list)
    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)


def strip_seed(cfg: Config, seed: int | None = None) -> int:
    """The reset seed of the greedy episode ``dpnlab train`` draws (stream 2 of the run's seed),
    so that ``dpnlab rollout`` shows the same episode; ``seed`` replaces the run's seed in it."""
    return episode_seed(cfg.seed if seed is None else seed, 2, 0)


def play_greedy(cfg: Config, agent, seed: int) -> Episode:
    """At most T greedy steps of ``agent`` (anything with ``act(obs, greedy=True)``) from
    ``reset(seed=seed)`` (``render_mode="rgb_array"``), recording frames, inputs, actions, rewards."""
    env = make_env(cfg, render_mode="rgb_array")
    ep = Episode(seed=seed)
    try:
        obs, _ = env.reset(seed=seed)
        ep.frames.append(np.asarray(env.render()))
        for _ in range(cfg.learn.steps):
            a = int(agent.act(obs, greedy=True))
            ep.observations.append(np.asarray(obs))
            obs, r, term, trunc, _ = env.step(a)
            ep.actions.append(a)
            ep.rewards.append(float(r))
            ep.frames.append(np.asarray(env.render()))
            if term or trunc:
                break
    finally:
        env.close()
    return ep
