"""Deep P-Network and Dueling DPN (the paper's §4): DQN with DPP's target operator.

Like PFRL's ``agents/dpp.py``, DPN is a small subclass of DQN. What changes:

* the teaching signal: Eq. 13, ``y = P(s,a;θ⁻) − L_η P(s;θ⁻) + r + γ L_η P(s';θ⁻)``;
* the policy: actions are sampled from ``softmax(η P)`` (Eq. 11), no ε;
* the value read from the net: ``V = L_η P`` (Eq. 10), used by the Bellman error.

The schedule (Algorithm 1's per-episode ``UpdatePNetwork`` over local memory D) is the
config's ``learn.update_every``, shared with DQN
(:func:`dpnlab.agents.schedule.update_p_network`).
"""

from __future__ import annotations

import numpy as np
import torch

from dpnlab import diagnostics, targets
from dpnlab.agents import dqn
from dpnlab.errors import Diverged
from dpnlab.memory import Batch


class Agent(dqn.Agent):
    head = "p"

    def policy_probs(self, out: torch.Tensor) -> torch.Tensor:
        return targets.policy(out, self.eta)

    def state_value(self, out: torch.Tensor) -> torch.Tensor:
        return targets.soft_value(out, self.eta, self.algo.operator)

    def act(self, obs: np.ndarray, greedy: bool = False) -> int:
        out = self.outputs(torch.from_numpy(np.asarray(obs))[None])[0]
        if not torch.isfinite(out).all():
            raise Diverged("non-finite action preferences while acting")
        if greedy:
            return int(out.argmax())
        probs = self.policy_probs(out.double()).cpu().numpy()
        return int(self.rng.choice(self.n_actions, p=probs / probs.sum()))

    @torch.no_grad()
    def measured_outputs(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Dueling DPN: P from the V and A streams of the same pass, and their diagnostics
        (max η·A, Eq. 17's penalty: :func:`dpnlab.diagnostics.dueling_streams`)."""
        if getattr(self.net, "head", None) != "dueling_p":   # a test's table net has no head
            return super().measured_outputs(obs)
        outs, advs = [], []
        for chunk in obs.split(dqn.SIGNAL_CHUNK):
            z = self.net.torso(chunk.to(self.device))
            v, adv = self.net.value(z), self.net.advantage(z)
            outs.append(targets.dueling_p(v, adv, self.eta))
            advs.append(adv)
        return torch.cat(outs), diagnostics.dueling_streams(torch.cat(advs), self.eta)

    @torch.no_grad()
    def teaching_signal(self, batch: Batch, out: torch.Tensor | None = None,
                        next_out: torch.Tensor | None = None) -> torch.Tensor:
        p_s = self.outputs(batch.obs, self.target) if out is None else out
        p_next = self.outputs(batch.next_obs, self.target) if next_out is None else next_out
        d = self.device
        return targets.dpn_signal(p_s, batch.actions.to(d), batch.rewards.to(d), p_next,
                                  batch.terminated.to(d), self.eta, self.learn.gamma, self.algo.operator)
