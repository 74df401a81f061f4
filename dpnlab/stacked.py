"""S independent agents of one configuration trained together: stacked parameters (issue 8).

At batch 32 the Nature CNN is overhead-bound on a CPU (DESIGN.md, "Performance notes"): a
single seed's minibatch leaves most of the machine idle. Seeds are independent, so their
minibatches can go through the network *together*: the S copies of
:class:`dpnlab.nets.ImageNet` are stacked with :func:`torch.func.stack_module_state` and run
with :func:`torch.func.functional_call` under :func:`torch.vmap` over the seed dimension
(``forward="vmap"``), or as grouped convolutions + batched matmuls (``forward="grouped"``).
Both are measured by ``bench/bench_stacked.py``.

What stays per seed, so that each seed learns exactly as it would alone
(``tests/test_stacked.py`` checks it against :meth:`dpnlab.agents.dqn.Agent.update`):

* its memory D (one :class:`dpnlab.memory.Memory` per seed; their tensors are stacked per
  update), its minibatch shuffles (the agent's own ``torch.Generator``), its θ⁻, its
  optimiser state and step count, its loss, its Bellman errors, its early stop
  (``learn.loss_threshold``) and its divergence: a seed whose loss turns non-finite stops
  alone, the others go on.
* Adam and RMSprop are elementwise, so one optimiser over the stacked tensors is S
  optimisers; :class:`StackedOptimizer` adds per-seed step counts and a mask so that a seed
  that has stopped (early stop, divergence) is left untouched while the others step.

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
import copy
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call, stack_module_state, vmap

from dpnlab import targets
from dpnlab.agents import dpn, dqn
from dpnlab.memory import Batch, Memory
from dpnlab.metrics import Diverged, backup_error
from dpnlab.nets import ImageNet

PRECISIONS = ("fp32", "bf16")
FORWARDS = ("vmap", "grouped")
SIGNAL_CHUNK = dqn.SIGNAL_CHUNK  # rows per seed per no-grad pass over D, as in the single-seed path

Params = dict[str, Tensor]

if TYPE_CHECKING:
    from dpnlab.config import Config


def stackable(agent: object, cfg: Config) -> bool:
    """Whether a seed's updates can run in the stacked pass: the plain DQN/DPN agents (the
    baselines' own ``update`` differs) under Algorithm 1's schedules (not DQN's per-step one)."""
    return type(agent) in (dqn.Agent, dpn.Agent) and cfg.learn.update_every != "step"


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


# ----------------------------------------------------------------------------- forward passes
def _sub(params: Params, prefix: str) -> Params:
    return {k[len(prefix):]: v for k, v in params.items() if k.startswith(prefix)}


class StackedForward:
    """Outputs (S, B, |A|) float32 of S stacked ImageNets on uint8 inputs (S, B, H, W, C).

    ``mode="vmap"``: ``functional_call`` of the meta-device template under ``torch.vmap``
    (PyTorch lowers the batched conv to a grouped one itself). ``mode="grouped"``: the same
    maths written out with ``groups=S`` convolutions over channel-concatenated inputs and
    ``baddbmm`` for the fc layers. The head's outputs are cast to float32 *before* the dueling
    aggregation, so under bf16 autocast only the convolutions and matmuls run in bf16.
    """

    memory_format = torch.contiguous_format   # of the grouped pass (bench: channels_last, measured no gain)

    def __init__(self, template: ImageNet, mode: str = "vmap"):
        if mode not in FORWARDS:
            raise ValueError(f"forward: must be one of {FORWARDS}, got {mode!r}")
        self.base = copy.deepcopy(template).to("meta")
        self.mode = mode
        self.dueling = self.base.head.startswith("dueling")
        self.convs = [m for m in self.base.torso.convs if isinstance(m, nn.Conv2d)]
        self.conv_names = [f"torso.convs.{i}" for i, m in enumerate(self.base.torso.convs)
                           if isinstance(m, nn.Conv2d)]
        self._vmapped = vmap(self._one)

    def __call__(self, params: Params, obs: Tensor) -> Tensor:
        if self.mode == "vmap":
            return self._vmapped(params, obs)
        return self._grouped(params, obs)

    def _aggregate(self, v: Tensor | None, out: Tensor) -> Tensor:
        """Head → outputs in fp32: Eq. 17 (dueling P), V + A − mean A (dueling Q) or plain."""
        out = out.float()
        if v is None:
            return out
        shape = out.shape
        v, adv = v.float().reshape(-1, 1), out.reshape(-1, shape[-1])
        if self.base.head == "dueling_p":
            return targets.dueling_p(v, adv, self.base.eta).reshape(shape)
        return targets.dueling_q(v, adv).reshape(shape)

    # one seed, vmapped over the stack
    def _one(self, params: Params, obs: Tensor) -> Tensor:
        z = functional_call(self.base.torso, _sub(params, "torso."), (obs,))

        def mlp(name: str) -> Tensor:
            return functional_call(getattr(self.base, name), _sub(params, name + "."), (z,))

        if self.dueling:
            return self._aggregate(mlp("value"), mlp("advantage"))
        return self._aggregate(None, mlp("out"))

    # all seeds at once, written out
    def _grouped(self, params: Params, obs: Tensor) -> Tensor:
        S, B, H, W, C = obs.shape
        fmt = self.memory_format
        x = obs.permute(1, 0, 4, 2, 3).reshape(B, S * C, H, W).float().div_(255.0).contiguous(memory_format=fmt)
        for name, conv in zip(self.conv_names, self.convs):
            w, b = params[name + ".weight"], params[name + ".bias"]
            x = F.conv2d(x, w.reshape(-1, *w.shape[2:]).contiguous(memory_format=fmt), b.reshape(-1),
                         stride=conv.stride, padding=conv.padding, groups=S).relu_()
        z = x.contiguous().reshape(B, S, -1).transpose(0, 1)   # (S, B, features), per seed C-major as nn.Flatten

        def mlp(name: str) -> Tensor:
            h = torch.baddbmm(params[f"{name}.0.bias"][:, None], z, params[f"{name}.0.weight"].transpose(1, 2))
            return torch.baddbmm(params[f"{name}.2.bias"][:, None], h.relu(),
                                 params[f"{name}.2.weight"].transpose(1, 2))

        if self.dueling:
            return self._aggregate(mlp("value"), mlp("advantage"))
        return self._aggregate(None, mlp("out"))


# ----------------------------------------------------------------------------- optimiser
class StackedOptimizer:
    """Adam or RMSprop over stacked tensors, with a step count per seed and a seed mask.

    Both are elementwise, so over a stacked tensor they are S independent optimisers (the
    formulas below are torch's ``_single_tensor_adam``/``_single_tensor_rmsprop``, defaults of
    :class:`dpnlab.agents.dqn.Agent`). What torch's optimisers cannot do is skip a seed: their
    step count is one per tensor. Here each seed has its own count (Adam's bias correction)
    and ``active`` leaves stopped seeds' parameters and state bit-identical.

    The usual case — Adam, the stepping seeds all at the same count — goes through torch's
    fused Adam kernel over the stacked tensors (one pass instead of ~9 elementwise ones over
    S × 1.7–3.3 M parameters: at batch 32 the optimiser is a large part of a step, see
    :func:`dpnlab.agents.dqn.make_adam`); the formulas below are the fallback and the masked path.
    """

    def __init__(self, params: Params, n_seeds: int, kind: str, lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 alpha: float = 0.95, rms_eps: float = 0.01):
        if kind not in ("adam", "rmsprop"):
            raise ValueError(f"optimizer: must be adam or rmsprop, got {kind!r}")
        self.params, self.n_seeds, self.kind, self.lr = params, n_seeds, kind, float(lr)
        self.betas, self.eps, self.alpha, self.rms_eps = betas, eps, alpha, rms_eps
        self.steps = [0] * n_seeds
        # the same rule as the single-seed agents' make_adam: torch has fused Adam kernels for these
        self.fused = kind == "adam" and next(iter(params.values())).device.type in ("cpu", "cuda")
        names = ("exp_avg", "exp_avg_sq") if kind == "adam" else ("square_avg",)
        self.state: dict[str, Params] = {k: {n: torch.zeros_like(p, memory_format=torch.preserve_format)
                                             for n, p in params.items()} for k in names}

    @torch.no_grad()
    def step(self, grads: Sequence[Tensor], active: Sequence[bool]) -> None:
        """One step for the seeds with ``active[s]``; the others' parameters and state stay put."""
        every = all(active)
        for s, on in enumerate(active):
            self.steps[s] += int(on)
        counts = {k for k, on in zip(self.steps, active) if on}
        if self.fused and len(counts) == 1:
            self._fused_adam(grads, counts.pop(), active)
            return
        first = next(iter(self.params.values()))
        scalars: tuple[Tensor, ...] = ()
        if self.kind == "adam":   # per-seed bias corrections, in double as torch computes them in Python
            b1, b2 = self.betas
            steps = [max(k, 1) for k in self.steps]          # a seed at step 0 is masked anyway
            scalars = (torch.tensor([-self.lr / (1 - b1 ** k) for k in steps], dtype=first.dtype, device=first.device),
                       torch.tensor([(1 - b2 ** k) ** 0.5 for k in steps], dtype=first.dtype, device=first.device))
        on_t = None if every else torch.tensor(list(active), device=first.device)
        for (name, p), g in zip(self.params.items(), grads):
            shape = (-1, *([1] * (p.dim() - 1)))
            mask = None if on_t is None else on_t.view(shape)
            if self.kind == "adam":
                self._adam(name, p, g, mask, scalars[0].view(shape), scalars[1].view(shape))
            else:
                self._rmsprop(name, p, g, mask)

    def _fused_adam(self, grads: Sequence[Tensor], count: int, active: Sequence[bool]) -> None:
        """torch's fused Adam over every stacked tensor, the active seeds all at step ``count``;
        stopped seeds' slices are put back after it, so an active seed's numbers are the same
        whichever others are stopped (bit-identical: the seed-isolation test)."""
        from torch.optim.adam import adam
        params = list(self.params.values())
        m, v = [self.state["exp_avg"][n] for n in self.params], [self.state["exp_avg_sq"][n] for n in self.params]
        stopped = [s for s, on in enumerate(active) if not on]
        kept = [(t, t[stopped].clone()) for t in (*params, *m, *v)] if stopped else []
        b1, b2 = self.betas
        adam(params, [g.contiguous() for g in grads], m, v, [],
             [torch.tensor(float(count - 1), device=p.device) for p in params],   # the kernel adds the step
             fused=True, amsgrad=False, beta1=b1, beta2=b2, lr=self.lr, weight_decay=0.0, eps=self.eps,
             maximize=False)
        for t, old in kept:
            t[stopped] = old

    def _adam(self, name: str, p: Tensor, g: Tensor, mask: Tensor | None, neg_step_size: Tensor,
              bc2_sqrt: Tensor) -> None:
        b1, b2 = self.betas
        m, v = self.state["exp_avg"][name], self.state["exp_avg_sq"][name]
        if mask is None:   # every seed steps: in place, torch's own sequence of operations
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            p.add_(m.mul(neg_step_size).div_((v.sqrt() / bc2_sqrt).add_(self.eps)))
            return
        m_new = m.lerp(g, 1 - b1)
        v_new = v.mul(b2).addcmul_(g, g, value=1 - b2)
        p_new = p.add(m_new.mul(neg_step_size).div_((v_new.sqrt() / bc2_sqrt).add_(self.eps)))
        for dst, new in ((m, m_new), (v, v_new), (p, p_new)):
            dst.copy_(torch.where(mask, new, dst))

    def _rmsprop(self, name: str, p: Tensor, g: Tensor, mask: Tensor | None) -> None:
        sq = self.state["square_avg"][name]
        if mask is None:
            sq.mul_(self.alpha).addcmul_(g, g, value=1 - self.alpha)
            p.addcdiv_(g, sq.sqrt().add_(self.rms_eps), value=-self.lr)
            return
        sq_new = sq.mul(self.alpha).addcmul_(g, g, value=1 - self.alpha)
        p_new = p.addcdiv(g, sq_new.sqrt().add_(self.rms_eps), value=-self.lr)
        for dst, new in ((sq, sq_new), (p, p_new)):
            dst.copy_(torch.where(mask, new, dst))


# ----------------------------------------------------------------------------- the group
@dataclass
class StackedUpdate:
    """What one stacked UpdatePNetwork returns, per seed."""

    losses: list[float]                      # mean minibatch loss (as Agent.update returns), nan if none
    epoch_losses: list[list[float]]          # mean loss of every epoch run, in order
    diverged: dict[int, Diverged] = field(default_factory=dict)   # seeds stopped in this call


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

    @torch.no_grad()
    def _sync_target(self, s: int) -> None:
        for name, p in self.params.items():
            self.tparams[name][s].copy_(p[s])

    # ---- Algorithm 1
    def update(self, memories: Sequence[Memory | None], n_updates: int) -> StackedUpdate:
        """UpdatePNetwork(θ, θ⁻, D, N) for all seeds at once (``dqn.Agent.update`` per seed).

        Per seed: N sub-problems, each U epochs of its own shuffles of its own D against its
        fixed θ⁻ (signals computed once per sub-problem), stopping early when the epoch's mean
        loss is under ``learn.loss_threshold``; then its Bellman error is logged and θ⁻ ← θ.
        Each pass of the loop is one epoch for every seed still at work: a seed that stops a
        sub-problem early just starts its next one (new signals for it alone), and a seed done
        with all N (or diverged, or stopped) is masked while the others finish; a seed whose
        memory is ``None`` sits this call out (its D may differ in size). Losses stay on
        the device: read once per sub-problem (and per epoch only when a loss threshold is set,
        as the single-seed path does).
        """
        if len(memories) != self.S:
            raise ValueError(f"update: {len(memories)} memories for {self.S} seeds")
        given = [m for m in memories if m is not None]
        sizes = {len(m) for m in given}
        if len(sizes) != 1 or 0 in sizes:
            raise ValueError(f"update: every seed's D must hold the same number (>0) of transitions, got {sizes}")
        n = sizes.pop()
        # a seed left out (None) is masked for the whole call; it carries another seed's D as padding
        skip = {s for s, m in enumerate(memories) if m is None}
        batches = [(m if m is not None else given[0]).all() for m in memories]
        data = stack_batches(batches).to(self.device)
        U, bs, thr = self.learn.epochs, self.learn.batch_size, float(self.learn.loss_threshold)
        rows = torch.arange(self.S, device=self.device)[:, None]
        active = [n_updates > 0 and s not in self.stopped and s not in skip for s in range(self.S)]
        sub_done, epochs_done, steps = [0] * self.S, [0] * self.S, [0] * self.S
        need_signal = list(active)
        y_all = torch.zeros(self.S, n, device=self.device)
        loss_sum = torch.zeros(self.S, device=self.device)
        epoch_log: list[tuple[Tensor, list[bool]]] = []
        result = StackedUpdate(losses=[math.nan] * self.S, epoch_losses=[[] for _ in range(self.S)])

        while any(active):
            if any(need_signal):
                fresh = torch.tensor(need_signal, device=self.device)[:, None]
                y_all = torch.where(fresh, self.teaching_signal(data), y_all)
                need_signal = [False] * self.S
            perm = torch.stack([torch.randperm(n, generator=a.gen) if active[s] else torch.arange(n)
                                for s, a in enumerate(self.agents)]).to(self.device)
            mb_losses = []
            for idx in perm.split(bs, dim=1):
                mb_losses.append(self._descend(data.obs[rows, idx], data.actions[rows, idx],
                                               y_all[rows, idx], active))
            per_mb = torch.stack(mb_losses, dim=1)                     # (S, minibatches)
            on = torch.tensor(active, device=self.device)
            loss_sum += torch.where(on, per_mb.sum(1), 0.0)
            epoch_mean = per_mb.mean(1)
            epoch_log.append((epoch_mean, list(active)))
            for s in range(self.S):
                if active[s]:
                    steps[s] += per_mb.shape[1]
                    epochs_done[s] += 1
            below = epoch_mean.tolist() if thr > 0 else [math.inf] * self.S
            ending = [s for s in range(self.S) if active[s] and (epochs_done[s] == U or below[s] < thr)]
            if ending:
                self._end_subproblems(ending, epoch_mean, batches, result)
                for s in ending:
                    epochs_done[s] = 0
                    sub_done[s] += 1
                    if s in result.diverged or sub_done[s] == n_updates:
                        active[s] = False
                    else:
                        need_signal[s] = True

        sums = loss_sum.tolist()
        for mean, was_active in epoch_log:
            for s, value in enumerate(mean.tolist()):
                if was_active[s]:
                    result.epoch_losses[s].append(value)
        for s, a in enumerate(self.agents):
            a.grad_steps += steps[s]
            if steps[s]:
                result.losses[s] = sums[s] / steps[s]
        return result

    def _end_subproblems(self, ending: list[int], last_epoch: Tensor, batches: list[Batch],
                         result: StackedUpdate) -> None:
        """End of a sub-problem for ``ending``: divergence check, Eq. 18 per target update, θ⁻ ← θ.

        The Bellman error goes through :func:`dpnlab.metrics.backup_error` on the agent itself
        (its net and target are views of the stacks): the very code of the single-seed path.
        """
        sub_loss = last_epoch.tolist()    # one read per sub-problem
        for s in ending:
            if not math.isfinite(sub_loss[s]):
                result.diverged[s] = Diverged(f"non-finite loss ({sub_loss[s]}) in UpdatePNetwork")
                self.stopped.add(s)
                continue
            a = self.agents[s]
            a.backup_errors.append(backup_error(a, a.target, batches[s]))
            self._sync_target(s)


def make_group(agent_factory: Callable[[int], dqn.Agent], seeds: Sequence[int], precision: str = "fp32",
               forward: str = "vmap") -> StackedAgents:
    """Convenience for the loop and the bench: ``agent_factory(seed)`` per seed, stacked."""
    return StackedAgents([agent_factory(s) for s in seeds], precision=precision, forward=forward)
