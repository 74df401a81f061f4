"""Per-iteration diagnostics: the Bellman error of Eq. 18, how far the policy moved (KL) and
how random it still is (entropy), all over the transitions in local memory D.

Two Bellman errors are logged (docs/usage.md, "Tracking"):

* ``bellman_error`` — per target update (:func:`backup_error`): V̂_t from the sub-problem's
  θ⁻, V̂_t+1 from θ at its end, averaged over the iteration's target updates. The fit error
  of one DPP/Bellman backup, comparable across algorithms whatever their schedule: the
  paper's Fig. 7 quantity.
* ``bellman_error_iter`` — the net before vs after the whole iteration. It mixes 10 target
  updates (DPN, Table 1) with one (per-step DQN), so it mostly measures value drift.
"""

from __future__ import annotations

import math

import torch

from dpnlab import targets
from dpnlab.errors import Diverged
from dpnlab.memory import Memory

#: what an env reports in ``info`` at an episode's last step (tasks/: reacher, cloth) → the
#: metric logged per iteration as ``train/<name>`` and ``eval/<name>`` (mean over its episodes)
OUTCOMES = {"is_success": "success", "distance": "final_distance", "flipped": "flipped",
            "fold_stage": "fold_stage"}


def episode_outcome(reward: float, info: dict) -> dict[str, float]:
    """An episode's outcome from its last step: the step's reward (``final_reward``) and each
    measure of :data:`OUTCOMES` the env reported (the paper reports these, not the mean reward:
    "about 80 % turned over", "folded")."""
    out = {"final_reward": float(reward)}
    for key, name in OUTCOMES.items():
        if key in info and info[key] is not None:
            out[name] = float(info[key])
    return out


def outcome_metrics(prefix: str, outcomes: list[dict[str, float]]) -> dict[str, float]:
    """``<prefix>/<name>``: the mean over episodes of each outcome every episode reported."""
    if not outcomes:
        return {}
    names = set(outcomes[0]).intersection(*outcomes[1:])
    return {f"{prefix}/{n}": sum(o[n] for o in outcomes) / len(outcomes) for n in sorted(names)}


def check_divergence(metrics: dict[str, float], limit: float) -> None:
    """Raise :class:`Diverged` when a learning quantity is NaN/inf or beyond ``limit`` in size.

    The paper reports that very large η diverges (exp(η·A) in Eq. 17 overflows, L_η amplifies
    errors): such a run must stop with a clear reason rather than log NaNs for an hour.
    """
    for key in ("loss", "bellman_error", "bellman_error_iter", "max_abs_output"):
        v = metrics.get(key)
        if v is None:
            continue
        if math.isinf(v) or (math.isnan(v) and key != "loss"):
            raise Diverged(f"{key} is {v}")
        if not math.isnan(v) and abs(v) > limit:
            raise Diverged(f"{key} = {v:.3g} exceeds learn.diverge_above={limit:g}")


@torch.no_grad()
def backup_error(agent, old: torch.nn.Module, data, out=None, old_next=None) -> float:
    """Eq. 18 for one target update: mean |V_θ(s) − (r + γ V_θ⁻(s'))| over ``data``, where
    ``old`` is the sub-problem's θ⁻ and ``agent.net`` is θ at its end. ``out``/``old_next``: θ's
    outputs on the states and θ⁻'s on the next states, where the caller has them already."""
    d = agent.device
    out = agent.outputs(data.obs) if out is None else out
    old_next = agent.outputs(data.next_obs, old) if old_next is None else old_next
    residual = targets.bellman_residual(agent.state_value(out), data.rewards.to(d), agent.state_value(old_next),
                                        data.terminated.to(d), agent.learn.gamma)
    return float(residual.mean())


@torch.no_grad()
def iteration_metrics(agent, before: torch.nn.Module, memory: Memory, window: int) -> dict[str, float]:
    """Metrics of one iteration from the network ``before`` its updates and ``agent.net`` after.

    * ``bellman_error`` (Eq. 18, per target update): the mean of ``agent.backup_errors``
      (filled by the agent at each θ⁻ ← θ, see :func:`backup_error`), when there were any;
    * ``bellman_error_iter``: mean |V_after(s) − (r + γ V_before(s'))| over D, V = L_η P for
      DPN/DDPN and V = E_π Q under the acting policy for DQN/DDQN (``agent.state_value``);
    Agents without a value function (``agent.has_value`` False: supervised, random) log neither.
    * ``policy_kl``: mean KL(π_after ‖ π_before) over the states of D;
    * ``entropy``: mean entropy of π_after over the states of D;
    * ``max_abs_output``: the largest |P| or |Q| on D (DPP's preferences grow with the action
      gaps; an explosion here is the first sign of divergence).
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
    out = {"policy_kl": float(kl.mean()), "entropy": float(entropy.mean()),
           "max_abs_output": float(out_after.abs().max())}
    if agent.has_value:
        out["bellman_error_iter"] = float(residual.mean())
        if agent.backup_errors:
            out["bellman_error"] = sum(agent.backup_errors) / len(agent.backup_errors)
    return out
