"""S independent agents of one configuration trained together: stacked parameters.

At batch 32 the Nature CNN is overhead-bound on a CPU (DESIGN.md, "Performance notes"): a
single seed's minibatch leaves most of the machine idle. Seeds are independent, so their
minibatches can go through the network *together*: the S copies of
:class:`dpnlab.nets.ImageNet` are stacked with :func:`torch.func.stack_module_state` and run
with :func:`torch.func.functional_call` under :func:`torch.vmap` over the seed dimension
(``forward="vmap"``), or as grouped convolutions + batched matmuls (``forward="grouped"``).
Both are :class:`dpnlab.seeds.stacked_forward.StackedForward`, measured by ``bench/bench_stacked.py``.

What stays per seed, so that each seed learns exactly as it would alone
(``tests/test_stacked.py`` checks it against :meth:`dpnlab.agents.dqn.Agent.update`):

* its memory D (one :class:`dpnlab.memory.Memory` per seed; their tensors are stacked per
  update), its minibatch shuffles (the agent's own ``torch.Generator``), its θ⁻, its
  optimiser state and step count, its loss, its Bellman errors, its early stop
  (``learn.loss_threshold``) and its divergence: a seed whose loss turns non-finite stops
  alone, the others go on.
* Adam and RMSprop are elementwise, so one optimiser over the stacked tensors is S
  optimisers; :class:`dpnlab.seeds.stacked_optim.StackedOptimizer` adds per-seed step counts and a
  mask so that a seed that has stopped (early stop, divergence) is left untouched while the
  others step.

The S :class:`~dpnlab.agents.dqn.Agent` objects are kept: their ``net`` and ``target``
parameters become *views* into the stacked tensors, so acting, metrics and
``Agent.state_dict`` keep working per seed with no copies after an update
(:meth:`StackedAgents.export_optimizer_state` writes the optimiser state back before a
checkpoint).

``precision="bf16"`` runs the network passes under ``torch.autocast`` (bfloat16) with fp32
master weights; network outputs are cast to float32 before any teaching-signal or loss
arithmetic (the L_η log-sum-exp of :mod:`dpnlab.targets` and the dueling aggregation stay
fp32).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.func import stack_module_state

from dpnlab import targets
from dpnlab.agents import dpn, dqn, schedule
from dpnlab.memory import Batch, Memory
from dpnlab.seeds.stacked_forward import Params, StackedForward
from dpnlab.seeds.stacked_optim import StackedOptimizer

PRECISIONS = ("fp32", "bf16")
SIGNAL_CHUNK = dqn.SIGNAL_CHUNK  # rows per seed per no-grad pass over D, as in the single-seed path

if TYPE_CHECKING:
    from dpnlab.config import Config


def stackable(agent: object, cfg: Config) -> bool:
    """Whether a seed's updates can run in the stacked pass: the plain DQN/DPN agents (the
    baselines' own ``update`` differs) under Algorithm 1's schedules (not DQN's per-step one)."""
    return (type(agent) in (dqn.Agent, dpn.Agent) and cfg.learn.update_every != "step"
            and not cfg.learn.grad_clip      # StackedAgents._descend has no per-seed clip
            and not cfg.learn.drop_last)     # runs with it stay per seed (stacked: the same to float tolerance)


def stack_batches(batches: Sequence[Batch]) -> Batch:
    """S batches of equal length → one Batch whose tensors carry a leading seed dimension."""
    return Batch(*(torch.stack([getattr(b, k) for b in batches])
                   for k in ("obs", "actions", "rewards", "next_obs", "terminated")))


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """The context for the *network passes* only: bf16 autocast, or nothing for fp32."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision: must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


# ----------------------------------------------------------------------------- the group
class StackedAgents:
    """S agents (same class and config, different seeds) whose updates run stacked.

    ``agents`` are ordinary :class:`dqn.Agent`/:class:`dpn.Agent` objects (DQN, Dueling DQN,
    DPN, DDPN); after construction their parameters live in the stacked tensors (views), and
    their optimiser state in :class:`StackedOptimizer` (imported from ``agent.optim`` so a
    resumed agent carries on). ``precision`` and ``forward`` are per group.
    """

    def __init__(self, agents: Sequence[dqn.Agent], precision: str = "fp32", forward: str = "vmap"):
        if not agents:
            raise ValueError("StackedAgents: no agents")
        kinds = {type(a) for a in agents}
        if len(kinds) != 1 or kinds.pop() not in (dqn.Agent, dpn.Agent):
            raise ValueError("StackedAgents: all agents must be one of dqn.Agent, dpn.Agent (same class)")
        a0 = agents[0]
        if any(a.net.head != a0.net.head or a.device != a0.device for a in agents):
            raise ValueError("StackedAgents: agents differ in head or device")
        autocast(a0.device, precision)   # validates
        self.agents, self.S, self.device = list(agents), len(agents), a0.device
        self.precision, self.is_dpn = precision, isinstance(a0, dpn.Agent)
        self.algo, self.learn, self.eta = a0.algo, a0.learn, a0.eta
        self.fwd = StackedForward(a0.net, forward)
        params, buffers = stack_module_state([a.net for a in agents])
        if buffers:
            raise ValueError("StackedAgents: nets with buffers are not supported")
        self.params: Params = params
        with torch.no_grad():
            self.tparams: Params = {n: torch.stack([dict(a.target.named_parameters())[n].detach()
                                                    for a in agents]) for n in params}
        self.optim = self._import_optimizer()
        self._share_storage()
        self.stopped: set[int] = set()   # seeds left out of every later update (diverged, or stop())

    # ---- plumbing
    def _share_storage(self) -> None:
        """Point every agent's net/target parameters at its slice of the stacked tensors."""
        for s, a in enumerate(self.agents):
            for stack, module in ((self.params, a.net), (self.tparams, a.target)):
                for name, p in module.named_parameters():
                    p.data = stack[name].detach()[s]

    def _import_optimizer(self) -> StackedOptimizer:
        a0 = self.agents[0]
        group = a0.optim.param_groups[0]
        kind = "adam" if isinstance(a0.optim, torch.optim.Adam) else "rmsprop"
        if kind == "adam":
            opt = StackedOptimizer(self.params, self.S, kind, group["lr"], tuple(group["betas"]), group["eps"])
        else:
            opt = StackedOptimizer(self.params, self.S, kind, group["lr"], alpha=group["alpha"],
                                   rms_eps=group["eps"])
        with torch.no_grad():
            for s, a in enumerate(self.agents):
                for name, p in a.net.named_parameters():
                    st = a.optim.state.get(p)
                    if not st:
                        continue
                    opt.steps[s] = int(st["step"])
                    for key in opt.state:
                        opt.state[key][name][s].copy_(st[key])
        return opt

    def export_optimizer_state(self) -> None:
        """Write each seed's optimiser state into ``agent.optim`` (torch's format): before a
        checkpoint, so ``agent.state_dict()`` is complete and resumes alone or stacked."""
        for s, a in enumerate(self.agents):
            for name, p in a.net.named_parameters():
                st = {key: self.optim.state[key][name][s].detach().clone() for key in self.optim.state}
                st["step"] = torch.tensor(float(self.optim.steps[s]), device=p.device)   # fused Adam: on p's device
                a.optim.state[p] = st

    def stop(self, seed_index: int) -> None:
        """Leave seed ``seed_index`` out of all later updates (its parameters stay as they are)."""
        self.stopped.add(seed_index)

    # ---- passes
    def _forward_chunks(self, params: Params, obs: Tensor) -> Iterator[Tensor]:
        for chunk in obs.split(SIGNAL_CHUNK, dim=1):
            with autocast(self.device, self.precision):
                yield self.fwd(params, chunk)

    @torch.no_grad()
    def outputs(self, obs: Tensor, target: bool = False) -> Tensor:
        """Stacked outputs (S, n, |A|) float32 for uint8 obs (S, n, H, W, C), no gradients."""
        params = self.tparams if target else self.params
        return torch.cat(list(self._forward_chunks(params, obs.to(self.device))), dim=1)

    @torch.no_grad()
    def teaching_signal(self, data: Batch) -> Tensor:
        """y (S, n) from θ⁻ over all of the stacked D: Eq. 13 (DPN/DDPN) or Eq. 4 (DQN).

        The network passes are vmapped; the signal arithmetic runs on the flattened (S·n) rows
        in fp32, with :mod:`dpnlab.targets` exactly as the single-seed agents call it.
        """
        S, n = data.actions.shape
        nxt = self.outputs(data.next_obs, target=True).reshape(S * n, -1)
        r, term = data.rewards.reshape(-1), data.terminated.reshape(-1)
        if self.is_dpn:
            p_s = self.outputs(data.obs, target=True).reshape(S * n, -1)
            y = targets.dpn_signal(p_s, data.actions.reshape(-1), r, nxt, term, self.eta,
                                   self.learn.gamma, self.algo.operator)
        else:
            y = targets.dqn_signal(nxt, r, term, self.learn.gamma)
        return y.view(S, n)

    def _seed_losses(self, pred: Tensor, y: Tensor) -> Tensor:
        """(S,) per-seed mean loss: MSE (Eq. 14) or Huber, as ``Agent.loss`` per seed."""
        if getattr(self.algo, "loss", "mse") == "huber":
            return F.smooth_l1_loss(pred, y, reduction="none").mean(-1)
        return (pred - y).square().mean(-1)

    def _descend(self, obs: Tensor, actions: Tensor, y: Tensor, active: list[bool]) -> Tensor:
        """One gradient step for every active seed on its own minibatch; (S,) detached losses.

        The summed loss has ∂/∂θ_s = ∂loss_s/∂θ_s (the seeds share no parameter), so one
        backward pass gives each seed its own gradient.
        """
        with autocast(self.device, self.precision):
            out = self.fwd(self.params, obs)
        pred = out.float().gather(2, actions[..., None])[..., 0]
        per_seed = self._seed_losses(pred, y)
        if all(active):
            total = per_seed.sum()
        else:
            total = torch.where(torch.tensor(active, device=per_seed.device), per_seed, 0.0).sum()
        grads = torch.autograd.grad(total, list(self.params.values()))
        self.optim.step(grads, active)
        return per_seed.detach()

    # ---- Algorithm 1
    def update(self, memories: Sequence[Memory | None], n_updates: int) -> schedule.UpdateResult:
        """UpdatePNetwork(θ, θ⁻, D, N) for all seeds at once (``dqn.Agent.update`` per seed).

        The schedule is the single-seed path's, :func:`dpnlab.agents.schedule.update_p_network`
        (per seed: its own shuffles, early stop and divergence); this group's stacked passes
        are :class:`StackedLearner`'s. A seed whose memory is ``None`` sits this call out (its
        D may differ in size), and a seed that diverged here is left out of every later call.
        """
        if len(memories) != self.S:
            raise ValueError(f"update: {len(memories)} memories for {self.S} seeds")
        given = [m for m in memories if m is not None]
        sizes = {len(m) for m in given}
        if len(sizes) != 1 or 0 in sizes:
            raise ValueError(f"update: every seed's D must hold the same number (>0) of transitions, got {sizes}")
        # a seed left out (None) is masked for the whole call; it carries another seed's D as padding
        learner = StackedLearner(self, [(m if m is not None else given[0]).all() for m in memories])
        active = [s not in self.stopped and m is not None for s, m in enumerate(memories)]
        result = schedule.update_p_network(learner, n_updates, self.learn, active)
        self.stopped.update(result.diverged)
        return result


class StackedLearner:
    """A :class:`StackedAgents` group as :func:`dpnlab.agents.schedule.update_p_network`'s
    learner: S seeds' D stacked on the device, stepped in one pass.

    A sub-problem ends in the agent's own :meth:`dpnlab.agents.dqn.Agent.end_subproblem`
    (Eq. 18, the diagnostics, θ⁻ ← θ): its net and target are views of the stacks, so it is the
    very code of the single-seed path (the copy into the target's view is the stack's own slice copy).
    """

    def __init__(self, group: StackedAgents, batches: list[Batch]):
        self.group, self.batches = group, batches
        self.data = stack_batches(batches).to(group.device)
        self.gens, self.device = [a.gen for a in group.agents], group.device
        self.size = len(batches[0])
        self.rows = torch.arange(group.S, device=group.device)[:, None]
        self.y = torch.zeros(group.S, self.size, device=group.device)

    def signals(self, fresh: Sequence[bool]) -> None:
        keep = torch.tensor(list(fresh), device=self.device)[:, None]
        self.y = torch.where(keep, self.group.teaching_signal(self.data), self.y)

    def step(self, idx: Tensor, active: Sequence[bool]) -> Tensor:
        d, rows = self.data, self.rows
        losses = self.group._descend(d.obs[rows, idx], d.actions[rows, idx], self.y[rows, idx], active)
        for a, on in zip(self.group.agents, active):
            a.grad_steps += on
        return losses

    def end_subproblem(self, s: int, stats: dict) -> None:
        self.group.agents[s].end_subproblem(self.batches[s], stats=stats)


def make_group(agent_factory: Callable[[int], dqn.Agent], seeds: Sequence[int], precision: str = "fp32",
               forward: str = "vmap") -> StackedAgents:
    """Convenience for the loop and the bench: ``agent_factory(seed)`` per seed, stacked."""
    return StackedAgents([agent_factory(s) for s in seeds], precision=precision, forward=forward)
