"""Supervised baseline of the paper's figures: a classifier of the demonstrations' (s, a)
pairs (cross-entropy), acting greedily. It learns nothing from its own experience."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dpnlab.agents import dqn
from dpnlab.memory import Memory


class Agent(dqn.Agent):
    head = "q"  # logits over actions
    has_value = False   # no value function: no Bellman error is logged

    def epsilon(self) -> float:
        return 0.0

    def policy_probs(self, out: torch.Tensor) -> torch.Tensor:
        return torch.softmax(out, -1)

    def state_value(self, out: torch.Tensor) -> torch.Tensor:
        return torch.zeros(out.shape[0], device=out.device)  # no value function: Bellman error is not defined

    def learn_step(self, memory: Memory) -> float | None:
        return None

    def update(self, memory: Memory, n_updates: int, precompute: bool = True) -> float:
        return float("nan")

    def initialise(self, memory: Memory, n_updates: int) -> float:
        """Fit the demonstrations: K·U epochs of cross-entropy over D."""
        data = memory.all()
        losses = []
        for _ in range(n_updates * self.learn.epochs):
            for idx in torch.randperm(len(data), generator=self.gen).split(self.learn.batch_size):
                mb = data.index(idx)
                logits = self.net(mb.obs.to(self.device))
                loss = F.cross_entropy(logits, mb.actions.to(self.device))
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                self.optim.step()
                losses.append(loss.detach())
        self.backup_errors.clear()
        return float(torch.stack(losses).mean())
