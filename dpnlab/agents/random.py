"""Uniform-random baseline: the floor every learning curve is read against."""

from __future__ import annotations

import numpy as np
import torch

from dpnlab.agents import supervised
from dpnlab.memory import Memory


class Agent(supervised.Agent):
    def policy_probs(self, out: torch.Tensor) -> torch.Tensor:
        return torch.full_like(out, 1.0 / self.n_actions)

    def act(self, obs: np.ndarray, greedy: bool = False) -> int:
        return int(self.rng.integers(self.n_actions))

    def initialise(self, memory: Memory, n_updates: int) -> float:
        return float("nan")
