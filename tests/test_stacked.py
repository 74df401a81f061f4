"""Seeds trained together (dpnlab/seeds/stacked.py): each seed must learn as it would alone.

The reference is the single-seed path, :meth:`dpnlab.agents.dqn.Agent.update`: the same
data, the same initial weights and generators, one UpdatePNetwork, the same parameters
(float tolerance: the stacked pass uses other kernels, e.g. grouped convolutions).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
import torch

from dpnlab.agents import agent_class, dqn
from dpnlab.config import validate
from dpnlab.memory import Memory
from dpnlab.nets import ImageNet
from dpnlab.seeds.stacked import StackedAgents
from dpnlab.seeds.stacked_forward import StackedForward
from dpnlab.seeds.stacked_optim import StackedOptimizer

SMALL_OBS = (36, 36, 1)     # as tests/test_agents.py: the smallest image the Nature torso takes
N_ACTIONS = 6
CPU = torch.device("cpu")
# Stacked vs single after 8 Adam steps (lr 1e-4, so |Δθ| ≈ 8e-4), measured: the difference is
# ≤ 1e-6 on all but ~1 of 10⁵ elements, whose gradient is a near-cancelling sum that Adam's
# m/√v normalisation amplifies (worst seen 1.03e-5); its L2 norm is ≤ 8e-5 of the update's.
# A schedule error (other minibatch, missing step, stale θ⁻) moves elements by whole steps.
TOL = 3e-5                  # max |θ_stacked − θ_single|: under a third of one Adam step
REL_TOL = 1e-3              # ‖θ_stacked − θ_single‖ / ‖θ_single − θ_start‖


pytestmark = pytest.mark.usefixtures("one_thread")   # conftest: the cores are shared; repeatable kernels


@functools.cache
def make_cfg(*overrides: str):
    """The composed and validated config, as ``dpnlab train <overrides>`` would see it (cached:
    composing is the slow part; seeds are set per agent with ``dataclasses.replace``)."""
    from hydra import compose, initialize_config_module
    with initialize_config_module("dpnlab_conf", version_base=None):
        dcfg = compose("config", overrides=["experiment=smoke", "device=cpu", "threads=1",
                                            "learn.batch_size=8", "learn.epochs=2",
                                            "learn.update_every=episode", *overrides])
    return validate(dcfg)


def agents(cfg, seeds) -> list[dqn.Agent]:
    cls = agent_class(cfg.algo.family)
    return [cls(dataclasses.replace(cfg, seed=s), SMALL_OBS, N_ACTIONS, CPU, cfg.total_steps) for s in seeds]


def random_memory(n: int, seed: int, reward_scale: float = 1.0) -> Memory:
    rng = np.random.default_rng(seed)
    mem = Memory(n, SMALL_OBS)
    for _ in range(n):
        mem.add(rng.integers(0, 256, SMALL_OBS, dtype=np.uint8), int(rng.integers(N_ACTIONS)),
                reward_scale * float(rng.normal()), rng.integers(0, 256, SMALL_OBS, dtype=np.uint8), False)
    return mem


def flat(net: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in net.parameters()])


def max_diff(a: torch.nn.Module, b: torch.nn.Module) -> float:
    return float((flat(a) - flat(b)).abs().max())


def assert_same_learning(alone: torch.nn.Module, together: torch.nn.Module, start: torch.Tensor) -> None:
    """θ after the stacked update = θ after the single-seed one, to float tolerance."""
    want, got = flat(alone), flat(together)
    assert float((got - want).abs().max()) < TOL
    assert float((got - want).norm() / (want - start).norm()) < REL_TOL


def params_equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


# ------------------------------------------------------------------------------ equality with Agent.update
@pytest.mark.parametrize("algo,extra,forward", [
    ("dqn", (), "vmap"),                       # Huber loss (conf/algo/dqn.yaml)
    ("dqn", ("algo.loss=mse",), "grouped"),
    ("dpn", (), "vmap"),
    ("dpn", (), "grouped"),
    ("ddpn", (), "vmap"),
    ("ddpn", (), "grouped"),
])
def test_stacked_update_equals_single_seed_updates(algo, extra, forward):
    cfg = make_cfg(f"algo={algo}", *extra)
    seeds, mems = (0, 1), [random_memory(16, 10 + s) for s in range(2)]
    alone, together = agents(cfg, seeds), agents(cfg, seeds)
    assert all(params_equal(a.net, b.net) for a, b in zip(alone, together))   # same initial weights
    start = [flat(a.net) for a in alone]
    ref = [a.update(m, n_updates=2) for a, m in zip(alone, mems)]
    out = StackedAgents(together, forward=forward).update(mems, n_updates=2)
    for a, b, r, got, s0 in zip(alone, together, ref, out.losses, start):
        assert_same_learning(a.net, b.net, s0)
        assert params_equal(b.net, b.target)                       # θ⁻ ← θ at the end
        assert got == pytest.approx(r, rel=1e-5)
        assert b.backup_errors == pytest.approx(a.backup_errors, rel=1e-5) and len(b.backup_errors) == 2
        assert b.grad_steps == a.grad_steps == 2 * 2 * 2          # N × U × |D|/batch
        assert torch.equal(a.gen.get_state(), b.gen.get_state())  # the same shuffles were drawn
    assert max_diff(together[0].net, together[1].net) > 1e-3       # and the seeds are different nets


def test_loss_threshold_stops_each_seed_alone():
    """Seed 0's rewards are ~0 (its loss is under the threshold after one epoch), seed 1's are
    large: the seeds leave lockstep, and each still matches its single-seed run."""
    cfg = make_cfg("algo=dpn", "learn.epochs=3", "learn.loss_threshold=0.5")
    mems = [random_memory(16, 10, reward_scale=0.01), random_memory(16, 11, reward_scale=3.0)]
    alone, together = agents(cfg, (0, 1)), agents(cfg, (0, 1))
    start = [flat(a.net) for a in alone]
    ref = [a.update(m, n_updates=2) for a, m in zip(alone, mems)]
    out = StackedAgents(together).update(mems, n_updates=2)
    assert alone[0].grad_steps < alone[1].grad_steps            # the case under test happened
    for a, b, r, got, s0 in zip(alone, together, ref, out.losses, start):
        assert b.grad_steps == a.grad_steps
        assert_same_learning(a.net, b.net, s0)
        assert params_equal(b.net, b.target)
        assert got == pytest.approx(r, rel=1e-5)
    assert [len(e) for e in out.epoch_losses] == [2, 6]


def test_drop_last_is_the_same_schedule_stacked():
    """learn.drop_last comes with the shared schedule: 20 = 2·8 + 4, no step on the 4."""
    cfg = make_cfg("algo=dpn", "learn.drop_last=true")
    mems = [random_memory(20, 10 + s) for s in range(2)]
    alone, together = agents(cfg, (0, 1)), agents(cfg, (0, 1))
    start = [flat(a.net) for a in alone]
    ref = [a.update(m, n_updates=2) for a, m in zip(alone, mems)]
    out = StackedAgents(together).update(mems, n_updates=2)
    for a, b, r, got, s0 in zip(alone, together, ref, out.losses, start):
        assert b.grad_steps == a.grad_steps == 2 * 2 * 2
        assert_same_learning(a.net, b.net, s0)
        assert got == pytest.approx(r, rel=1e-5)


# ------------------------------------------------------------------------------ isolation
@pytest.mark.parametrize("forward", ["vmap", "grouped"])
def test_changing_one_seeds_data_leaves_the_others_bit_identical(forward):
    cfg = make_cfg("algo=ddpn")
    mems = [random_memory(16, 10 + s) for s in range(3)]
    changed = list(mems)
    changed[1] = random_memory(16, 99)
    first, second = agents(cfg, (0, 1, 2)), agents(cfg, (0, 1, 2))
    StackedAgents(first, forward=forward).update(mems, n_updates=2)
    StackedAgents(second, forward=forward).update(changed, n_updates=2)
    assert params_equal(first[0].net, second[0].net) and params_equal(first[2].net, second[2].net)
    assert first[0].backup_errors == second[0].backup_errors
    assert not params_equal(first[1].net, second[1].net)


def test_a_diverging_seed_stops_alone():
    cfg = make_cfg("algo=dpn")
    mems = [random_memory(16, 10 + s) for s in range(3)]
    poisoned = list(mems)
    poisoned[1] = random_memory(16, 11)
    poisoned[1].rewards[:] = float("nan")
    clean, sick = agents(cfg, (0, 1, 2)), agents(cfg, (0, 1, 2))
    StackedAgents(clean).update(mems, n_updates=2)
    group = StackedAgents(sick)
    out = group.update(poisoned, n_updates=2)
    assert set(out.diverged) == {1} and group.stopped == {1}
    assert sick[1].grad_steps == 2 * 2 and sick[0].grad_steps == 2 * 2 * 2  # seed 1: one sub-problem
    assert params_equal(clean[0].net, sick[0].net) and params_equal(clean[2].net, sick[2].net)
    frozen = flat(sick[1].net).view(torch.int32)                 # its NaNs, bit for bit
    group.update(poisoned, n_updates=1)                          # a stopped seed is left untouched
    assert torch.equal(flat(sick[1].net).view(torch.int32), frozen)
    assert sick[1].grad_steps == 2 * 2 and sick[0].grad_steps == 2 * 2 * 3


# ------------------------------------------------------------------------------ pieces
@pytest.mark.parametrize("head", ["q", "dueling_q", "p", "dueling_p"])
def test_stacked_forwards_equal_each_seeds_own_net(head):
    torch.manual_seed(0)
    nets = [ImageNet(SMALL_OBS, N_ACTIONS, head, eta=1.0) for _ in range(3)]
    params, _ = torch.func.stack_module_state(nets)
    obs = torch.randint(0, 256, (3, 5, *SMALL_OBS), dtype=torch.uint8)
    want = torch.stack([net(o) for net, o in zip(nets, obs)])
    for mode in ("vmap", "grouped"):
        got = StackedForward(nets[0], mode)(params, obs)
        assert got.shape == (3, 5, N_ACTIONS) and got.dtype == torch.float32
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind", ["adam", "rmsprop"])
def test_one_optimizer_over_stacked_tensors_equals_S_optimizers(kind):
    """Adam/RMSprop are elementwise: torch's optimiser over a stacked tensor = S of them, and
    StackedOptimizer = torch's; a masked seed = an optimiser that skipped that step."""
    def make(ps):
        if kind == "adam":
            return torch.optim.Adam(ps, lr=1e-3)
        return torch.optim.RMSprop(ps, lr=1e-3, alpha=0.95, eps=0.01)

    gen = torch.Generator().manual_seed(0)
    stacked = torch.randn(3, 4, 5, generator=gen)
    grads = [torch.randn(3, 4, 5, generator=gen) for _ in range(6)]
    active = [[True, True, True]] * 3 + [[True, False, True], [True, False, True], [True, True, True]]
    one = torch.nn.Parameter(stacked.clone())
    singles = [torch.nn.Parameter(stacked[s].clone()) for s in range(3)]
    ours = {"w": stacked.clone()}
    opt_one, opts = make([one]), [make([p]) for p in singles]
    opt_ours = StackedOptimizer(ours, 3, kind, 1e-3)
    for k, (g, on) in enumerate(zip(grads, active)):
        if k < 3:                                   # torch over the stack: all seeds step together
            one.grad = g.clone()
            opt_one.step()
        for s, p in enumerate(singles):
            if on[s]:
                p.grad = g[s].clone()
                opts[s].step()
        opt_ours.step([g], on)
        if k == 2:
            assert all(torch.equal(one.data[s], singles[s].data) for s in range(3))
    assert opt_ours.steps == [6, 4, 6]
    for s in range(3):
        torch.testing.assert_close(ours["w"][s], singles[s].data, atol=1e-7, rtol=1e-6)


def test_optimizer_state_goes_back_to_the_agents():
    """Stacked update, export, then a single-seed update = two single-seed updates."""
    cfg = make_cfg("algo=dpn")
    mems = [random_memory(16, 10 + s) for s in range(2)]
    alone, together = agents(cfg, (0, 1)), agents(cfg, (0, 1))
    start = [flat(a.net) for a in alone]
    for a, m in zip(alone, mems):
        a.update(m, 1)
        a.update(m, 1)
    group = StackedAgents(together)
    group.update(mems, 1)
    group.export_optimizer_state()
    for b, m in zip(together, mems):
        b.update(m, 1)            # the agent's own torch Adam, on its views of the stacks
    for a, b, s0 in zip(alone, together, start):
        assert_same_learning(a.net, b.net, s0)
        assert int(b.state_dict()["optim"]["state"][0]["step"]) == a.grad_steps == b.grad_steps
    again = StackedAgents(together)                     # and imports it when stacked again
    assert again.optim.steps == [a.grad_steps for a in alone]


# ------------------------------------------------------------------------------ bf16
def test_bf16_is_finite_close_to_fp32_and_learns():
    cfg = make_cfg("algo=ddpn", "learn.epochs=6")
    mems = [random_memory(32, 10 + s) for s in range(2)]
    runs = {}
    for precision in ("fp32", "bf16"):
        group = agents(cfg, (0, 1))
        start = [flat(a.net) for a in group]
        out = StackedAgents(group, precision=precision).update(mems, n_updates=1)
        runs[precision] = (group, start, out)
    (g32, start, o32), (g16, _, o16) = runs["fp32"], runs["bf16"]
    for s in range(2):
        assert torch.isfinite(flat(g16[s].net)).all()
        losses, ref = o16.epoch_losses[s], o32.epoch_losses[s]
        assert all(math.isfinite(v) for v in losses) and losses[-1] < losses[0]
        assert losses[0] - losses[-1] > 0.5 * (ref[0] - ref[-1])    # it learns about as fast as fp32
        assert o16.losses[s] == pytest.approx(o32.losses[s], rel=0.02)      # measured: 1e-4
        step32, step16 = flat(g32[s].net) - start[s], flat(g16[s].net) - start[s]
        assert float((step16 - step32).norm() / step32.norm()) < 0.2       # measured: 0.045
        assert not torch.equal(step16, step32)                     # and bf16 did run
