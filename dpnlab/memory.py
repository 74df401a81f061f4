"""Transition store on torch tensors: observations stay uint8 (4× smaller than float), a ring
buffer keeps the newest ``capacity`` transitions (DPN's local memory D is FIFO, DQN's global
replay is the same structure, larger). Its whole state is a dict of tensors, for checkpoints."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Batch:
    obs: torch.Tensor        # (B,H,W,C) uint8
    actions: torch.Tensor    # (B,) long
    rewards: torch.Tensor    # (B,) float32
    next_obs: torch.Tensor   # (B,H,W,C) uint8
    terminated: torch.Tensor  # (B,) float32, 1 = no bootstrap (truncation is not termination)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def index(self, idx: torch.Tensor) -> "Batch":
        return Batch(self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.terminated[idx])

    def to(self, device: torch.device) -> "Batch":
        return Batch(*(t.to(device, non_blocking=True) for t in
                       (self.obs, self.actions, self.rewards, self.next_obs, self.terminated)))


class Memory:
    """FIFO ring buffer of transitions (s, a, r, s', terminated)."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...]):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.obs = torch.zeros((capacity, *obs_shape), dtype=torch.uint8)
        self.next_obs = torch.zeros_like(self.obs)
        self.actions = torch.zeros(capacity, dtype=torch.long)
        self.rewards = torch.zeros(capacity, dtype=torch.float32)
        self.terminated = torch.zeros(capacity, dtype=torch.float32)
        self.pos = 0      # next write slot
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, terminated: bool) -> None:
        i = self.pos
        self.obs[i] = torch.from_numpy(np.asarray(obs))
        self.next_obs[i] = torch.from_numpy(np.asarray(next_obs))
        self.actions[i] = int(action)
        self.rewards[i] = float(reward)
        self.terminated[i] = float(terminated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def extend(self, batch: Batch) -> None:
        for j in range(len(batch)):
            self.add(batch.obs[j].numpy(), int(batch.actions[j]), float(batch.rewards[j]),
                     batch.next_obs[j].numpy(), bool(batch.terminated[j]))

    def _order(self) -> torch.Tensor:
        """Indices of the stored transitions, oldest first."""
        start = self.pos if self.size == self.capacity else 0
        return (torch.arange(self.size) + start) % self.capacity

    def all(self, newest: int | None = None) -> Batch:
        """Every stored transition (oldest first), or only the ``newest`` ones."""
        idx = self._order()
        if newest is not None:
            idx = idx[-newest:]
        return self._batch(idx)

    def _batch(self, idx: torch.Tensor) -> Batch:
        return Batch(self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.terminated[idx])

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        return self._batch(torch.randint(0, self.size, (batch_size,), generator=generator))

    def state_dict(self) -> dict:
        """The stored slots as they lie in the ring (slot order, not age order) and the write
        position: :meth:`sample` draws slot indices, so a restored ring must put every
        transition back in its own slot, or a resumed run samples other transitions once the
        ring has wrapped. (Before the ring is full, slot order is age order.)"""
        n = self.size
        return {"capacity": self.capacity, "pos": self.pos, "obs": self.obs[:n].clone(),
                "actions": self.actions[:n].clone(), "rewards": self.rewards[:n].clone(),
                "next_obs": self.next_obs[:n].clone(), "terminated": self.terminated[:n].clone()}

    def load_state_dict(self, state: dict) -> None:
        self.__init__(int(state["capacity"]), tuple(state["obs"].shape[1:]))
        n = int(state["actions"].shape[0])
        for key in ("obs", "next_obs", "actions", "rewards", "terminated"):
            getattr(self, key)[:n] = state[key]
        # checkpoints from before "pos" was saved hold the ring oldest first
        self.size, self.pos = n, int(state.get("pos", n % self.capacity))
