"""One optimiser for S seeds' stacked parameters, each seed stepping (or not) on its own.

Its own module because it knows nothing of agents or networks: tensors with a leading seed
dimension in, the same tensors stepped out. :mod:`dpnlab.seeds.stacked` imports each seed's torch
optimiser state into it and writes it back before a checkpoint; ``tests/test_stacked.py``
checks it against torch's Adam and RMSprop seed by seed.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

Params = dict[str, Tensor]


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
