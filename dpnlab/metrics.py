"""Per-iteration diagnostics: the Bellman error of Eq. 18, how far the policy moved (KL) and
how random it still is (entropy), all over the transitions in local memory D."""

from __future__ import annotations

import torch

from dpnlab import targets
from dpnlab.memory import Memory


@torch.no_grad()
def iteration_metrics(agent, before: torch.nn.Module, memory: Memory, window: int) -> dict[str, float]:
    """Metrics of one iteration from the network ``before`` its updates and ``agent.net`` after.

    * ``bellman_error`` (Eq. 18): mean |V_after(s) − (r + γ V_before(s'))|, V = L_η P for
      DPN/DDPN and V = E_π Q under the acting policy for DQN/DDQN (``agent.state_value``);
    * ``policy_kl``: mean KL(π_after ‖ π_before) over the states of D;
    * ``entropy``: mean entropy of π_after over the states of D.
    """
    if len(memory) == 0:
        return {}
    data = memory.all(newest=window)
    d = agent.device
    out_after = agent.outputs(data.obs)
    out_before_s = agent.outputs(data.obs, before)
    out_before_next = agent.outputs(data.next_obs, before)
    residual = targets.bellman_residual(agent.state_value(out_after), data.rewards.to(d),
                                        agent.state_value(out_before_next), data.terminated.to(d),
                                        agent.learn.gamma)
    pi_after = agent.policy_probs(out_after).clamp_min(1e-12)
    pi_before = agent.policy_probs(out_before_s).clamp_min(1e-12)
    kl = (pi_after * (pi_after.log() - pi_before.log())).sum(-1)
    entropy = -(pi_after * pi_after.log()).sum(-1)
    return {"bellman_error": float(residual.mean()), "policy_kl": float(kl.mean()),
            "entropy": float(entropy.mean())}
