"""The forward pass of S stacked ImageNets at once: one seed dimension in front.

Its own module because it is the one part of the stacked design that is about the *network*:
:mod:`dpnlab.seeds.stacked` (the group's update: signals, losses, early stops, divergence) calls it,
and ``bench/bench_stacked.py`` measures its two modes side by side. The maths per seed is
:class:`dpnlab.nets.ImageNet`'s; ``tests/test_stacked.py`` checks both modes against it.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call, vmap

from dpnlab import targets
from dpnlab.nets import ImageNet

FORWARDS = ("vmap", "grouped")

Params = dict[str, Tensor]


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
