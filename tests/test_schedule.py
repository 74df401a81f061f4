"""Algorithm 1's UpdatePNetwork schedule (dpnlab/agents/schedule.py), on a scripted learner.

The learner takes no real step: seed s's minibatch loss is a constant of the seed, so what the
schedule does with it — how many epochs each sub-problem runs, when signals are recomputed,
which minibatches are drawn from which generator, what each sub-problem's end is told — can be
checked exactly. That the real learners give the same numbers as before the schedule was
shared is tests/test_agents.py's (one seed) and tests/test_stacked.py's (stacked vs alone).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from test_stacked import make_cfg

from dpnlab.agents import dpn, schedule
from dpnlab.errors import Diverged
from dpnlab.memory import Memory

SEEDS = (10, 11, 12, 13)


class Scripted:
    """S seeds whose losses are ``per_seed`` at every step; records what the schedule asks."""

    def __init__(self, per_seed: list[float], size: int):
        self.per_seed, self.size, self.device = torch.tensor(per_seed), size, torch.device("cpu")
        self.gens = [torch.Generator().manual_seed(s) for s in SEEDS[:len(per_seed)]]
        self.signal_calls: list[list[bool]] = []
        self.ends: list[tuple[int, dict]] = []
        self.rows: list[list[list[int]]] = [[] for _ in per_seed]   # per seed, per step: its rows of D
        self.widths: list[int] = []

    def signals(self, fresh):
        self.signal_calls.append(list(fresh))

    def step(self, idx, active):
        self.widths.append(idx.shape[1])
        for s, on in enumerate(active):
            if on:
                self.rows[s].append(idx[s].tolist())
        return self.per_seed.clone()

    def end_subproblem(self, s, stats):
        self.ends.append((s, {k: float(v) for k, v in stats.items()}))


def learn(**kw):
    return SimpleNamespace(**({"epochs": 3, "batch_size": 2, "loss_threshold": 0.5, "drop_last": False} | kw))


def test_each_seed_runs_its_own_subproblems_and_stops_alone():
    """Seed 0 is under the threshold after one epoch, seed 1 never is, seed 2's loss is NaN,
    seed 3 sits out: the seeds leave lockstep, and each follows Algorithm 1 on its own."""
    f01 = float(torch.tensor(0.1))
    learner = Scripted([0.1, 1.0, math.nan, 2.0], size=5)
    res = schedule.update_p_network(learner, 2, learn(), active=[True, True, True, False])
    # signals: all three at the start, seed 0 for its second sub-problem, seed 1 for its second
    assert learner.signal_calls == [[True, True, True, False], [True, False, False, False],
                                    [False, True, False, False]]
    assert learner.ends == [(0, {"loss_first": f01, "loss_last": f01, "epochs": 1.0})] * 2 + \
        [(1, {"loss_first": 1.0, "loss_last": 1.0, "epochs": 3.0})] * 2     # seed 2: no end, diverged
    assert set(res.diverged) == {2} and str(res.diverged[2]) == "non-finite loss (nan) in UpdatePNetwork"
    assert [len(r) for r in learner.rows] == [2 * 1 * 3, 2 * 3 * 3, 1 * 3 * 3, 0]   # N·epochs·⌈5/2⌉
    assert res.epoch_losses[:2] == [[f01] * 2, [1.0] * 6] and len(res.epoch_losses[2]) == 3
    assert res.epoch_losses[3] == []
    assert res.losses[:2] == [f01, 1.0] and math.isnan(res.losses[2]) and math.isnan(res.losses[3])
    # every epoch is a shuffle of D from the seed's own generator, drawn only while it is at work
    for s, epochs in enumerate((2, 6, 3, 0)):
        own = torch.Generator().manual_seed(SEEDS[s])
        want = [torch.randperm(5, generator=own).tolist() for _ in range(epochs)]
        got = [sum(learner.rows[s][e * 3:(e + 1) * 3], []) for e in range(epochs)]
        assert got == want
        assert torch.equal(learner.gens[s].get_state(), own.get_state())


@pytest.mark.parametrize("size,drop_last,widths", [
    (5, False, [2, 2, 1]),
    (5, True, [2, 2]),        # no step on the short remainder
    (2, True, [2]),           # D no larger than a minibatch: its one minibatch is kept
    (1, True, [1]),
])
def test_drop_last_skips_only_a_short_remainder(size, drop_last, widths):
    learner = Scripted([1.0], size=size)
    res = schedule.update_p_network(learner, 1, learn(epochs=1, drop_last=drop_last))
    assert learner.widths == widths and res.losses == [1.0]


def test_no_subproblems_take_no_step():
    learner = Scripted([1.0, 1.0], size=4)
    res = schedule.update_p_network(learner, 0, learn())
    assert learner.widths == [] and learner.signal_calls == [] and res.epoch_losses == [[], []]
    assert all(math.isnan(v) for v in res.losses)


def test_agent_update_raises_on_a_nonfinite_loss_before_the_target_copy():
    """One seed alone: a NaN loss ends the update with Diverged after the sub-problem's epochs,
    and θ⁻ is not overwritten with the broken θ."""
    cfg = make_cfg("algo=dpn")   # batch 8, 2 epochs
    rng = np.random.default_rng(0)
    mem = Memory(16, (36, 36, 1))
    for _ in range(16):
        mem.add(rng.integers(0, 256, (36, 36, 1), dtype=np.uint8), int(rng.integers(6)), math.nan,
                rng.integers(0, 256, (36, 36, 1), dtype=np.uint8), False)
    agent = dpn.Agent(cfg, (36, 36, 1), 6, torch.device("cpu"), cfg.total_steps)
    before = [p.clone() for p in agent.target.parameters()]
    with pytest.raises(Diverged, match=r"^non-finite loss \(nan\) in UpdatePNetwork$"):
        agent.update(mem, n_updates=2)
    assert agent.grad_steps == 2 * 2 and agent.target_updates == 0 and agent.backup_errors == []
    assert all(torch.equal(p, q) for p, q in zip(before, agent.target.parameters()))
