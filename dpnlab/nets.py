"""Networks: the Nature-DQN torso and the four heads (q, dueling_q, p, dueling_p).

Nets only map images to action values/preferences; the losses and teaching signals live in
:mod:`dpnlab.targets` and the agents. A Q-network and a P-network have the same shape: what
differs is how their output is trained and read, so ``p`` and ``q`` share one plain head and
the dueling heads differ only in the aggregation (Eq. 17 vs ``V + A − mean A``).
"""

from __future__ import annotations

import torch
from torch import nn

from dpnlab import targets

HEADS = ("q", "dueling_q", "p", "dueling_p")


class NatureTorso(nn.Module):
    """conv 32×8×8/4 → 64×4×4/2 → 64×3×3/1 (Mnih et al. 2015); input uint8 NHWC, scaled to [0,1] here."""

    def __init__(self, obs_shape: tuple[int, int, int]):
        super().__init__()
        h, w, c = obs_shape
        self.convs = nn.Sequential(
            nn.Conv2d(c, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            self.out_features = int(self.convs(torch.zeros(1, c, h, w)).shape[1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.permute(0, 3, 1, 2).float().div_(255.0)
        return self.convs(x)


def _mlp(n_in: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, 512), nn.ReLU(), nn.Linear(512, n_out))


class ImageNet(nn.Module):
    """Torso + head. ``head`` is one of :data:`HEADS`; dueling heads get two fc-512 streams."""

    def __init__(self, obs_shape: tuple[int, int, int], n_actions: int, head: str, eta: float = 1.0):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"head: unknown head {head!r} (known: {', '.join(HEADS)})")
        self.head, self.eta, self.n_actions = head, float(eta), n_actions
        self.torso = NatureTorso(obs_shape)
        n = self.torso.out_features
        if head.startswith("dueling"):
            self.value = _mlp(n, 1)
            self.advantage = _mlp(n, n_actions)
        else:
            self.out = _mlp(n, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        z = self.torso(obs)
        if self.head == "dueling_p":
            return targets.dueling_p(self.value(z), self.advantage(z), self.eta)
        if self.head == "dueling_q":
            return targets.dueling_q(self.value(z), self.advantage(z))
        return self.out(z)
