"""UpdatePNetwork(θ, θ⁻, D, N) of the paper's Algorithm 1: the schedule, written once.

One seed alone (:meth:`dpnlab.agents.dqn.Agent.update`) and S seeds stacked
(:meth:`dpnlab.seeds.stacked.StackedAgents.update`) run the same loop,
:func:`update_p_network`, so that a seed learns the same way on either path: N sub-problems,
each U epochs of its own shuffles of D against a fixed θ⁻ (signals computed once per
sub-problem), the epoch's mean loss under ``learn.loss_threshold`` ending a sub-problem early,
``learn.drop_last`` skipping the short last minibatch, and a non-finite loss stopping the seed.
What differs between the paths — how the nets pass over D and step — is a :class:`Learner`.

The loop is written for S seeds in lockstep (one seed is S = 1): each pass is one epoch for
every seed still at work. A seed that ends a sub-problem early starts its next one (new
signals for it alone) while the others go on with theirs, and a seed done with its N is
masked while the others finish; per seed, that is exactly the nested loop of Algorithm 1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import Tensor

from dpnlab.errors import Diverged


class Learner(Protocol):
    """The nets of S seeds (S = 1 for an agent alone), each with its memory D of ``size`` rows."""

    gens: Sequence[torch.Generator]   # each seed's own minibatch shuffles (CPU: the same on every device)
    device: torch.device
    size: int                         # |D|, the same for every seed

    def signals(self, fresh: Sequence[bool]) -> None:
        """Teaching signals on all of D from θ⁻, for the seeds flagged ``fresh`` (a new sub-problem)."""

    def step(self, idx: Tensor, active: Sequence[bool]) -> Tensor:
        """One gradient step for each active seed on its rows ``idx[s]`` of D; (S,) detached losses."""

    def end_subproblem(self, s: int, stats: dict[str, Any]) -> None:
        """Seed ``s`` ends a sub-problem: Eq. 18, the diagnostics (with ``stats``) and θ⁻ ← θ."""


@dataclass
class UpdateResult:
    """What one UpdatePNetwork returns, per seed."""

    losses: list[float]                      # mean minibatch loss, nan where the seed took no step
    epoch_losses: list[list[float]]          # mean loss of every epoch the seed ran, in order
    diverged: dict[int, Diverged] = field(default_factory=dict)   # seeds stopped by a non-finite loss


def update_p_network(learner: Learner, n_updates: int, learn: Any,
                     active: Sequence[bool] | None = None) -> UpdateResult:
    """N = ``n_updates`` sub-problems for every seed in ``active`` (default: all).

    Losses stay on the device: read once per sub-problem, and once per epoch only where a loss
    threshold is set (the epoch's mean decides whether the sub-problem goes on).
    """
    S, n = len(learner.gens), learner.size
    U, bs, thr = learn.epochs, learn.batch_size, float(learn.loss_threshold)
    drop_last = learn.drop_last and n > bs   # no step on the short remainder (450 = 14·32 + 2)
    active = [n_updates > 0 and on for on in (active if active is not None else [True] * S)]
    sub_done, epochs_done = [0] * S, [0] * S
    first_epoch: dict[int, Tensor] = {}      # each seed's current sub-problem's first epoch loss
    need_signal = list(active)
    log: list[tuple[Tensor, Tensor, list[bool]]] = []   # per epoch: (S, B) losses, (S,) means, who ran it
    diverged: dict[int, Diverged] = {}

    while any(active):
        if any(need_signal):
            learner.signals(need_signal)
            need_signal = [False] * S
        perm = torch.stack([torch.randperm(n, generator=g) if on else torch.arange(n)
                            for g, on in zip(learner.gens, active)]).to(learner.device)
        per_mb = torch.stack([learner.step(idx, active) for idx in perm.split(bs, dim=1)
                              if not (drop_last and idx.shape[1] < bs)], dim=1)
        epoch_mean = per_mb.mean(1)
        log.append((per_mb, epoch_mean, list(active)))
        for s in range(S):
            if active[s]:
                if epochs_done[s] == 0:
                    first_epoch[s] = epoch_mean[s]
                epochs_done[s] += 1
        means = epoch_mean.tolist() if thr > 0 else None
        ending = [s for s in range(S) if active[s] and (epochs_done[s] == U or (means is not None and means[s] < thr))]
        if ending and means is None:
            means = epoch_mean.tolist()   # one read per sub-problem
        for s in ending:
            if math.isfinite(means[s]):
                learner.end_subproblem(s, {"loss_first": first_epoch[s], "loss_last": epoch_mean[s],
                                           "epochs": float(epochs_done[s])})
            else:
                diverged[s] = Diverged(f"non-finite loss ({means[s]}) in UpdatePNetwork")
            epochs_done[s], sub_done[s] = 0, sub_done[s] + 1
            if s in diverged or sub_done[s] == n_updates:
                active[s] = False
            else:
                need_signal[s] = True
    return _result(S, log, diverged)


def _result(S: int, log: list[tuple[Tensor, Tensor, list[bool]]], diverged: dict[int, Diverged]) -> UpdateResult:
    """Per seed: the mean over all its minibatch losses (one flat mean, as one seed's list of
    them) and its epoch means, read from the device in one go."""
    result = UpdateResult(losses=[math.nan] * S, epoch_losses=[[] for _ in range(S)], diverged=diverged)
    if not log:
        return result
    stepped = [s for s in range(S) if any(ran[s] for _, _, ran in log)]
    flat = [torch.cat([per_mb[s] for per_mb, _, ran in log if ran[s]]).mean() for s in stepped]
    for s, value in zip(stepped, torch.stack(flat).tolist()):
        result.losses[s] = value
    for (_, _, ran), means in zip(log, torch.stack([m for _, m, _ in log]).tolist()):
        for s in range(S):
            if ran[s]:
                result.epoch_losses[s].append(means[s])
    return result
