"""What one sub-problem of UpdatePNetwork did to the fitted values: the runaway diagnostics.

Why: at Table 1's budget (U=80) DPN and DDPN seeds sometimes run away — the loss grows as
|P|², |P| by 10–30 % per target update — while the exact tabular DPP update stays bounded.
A per-iteration loss cannot tell which part goes first. So every target update θ⁻ ← θ
(Algorithm 1's sub-problem, or a per-step DQN's target copy) is measured on D with the
numbers below, and logged by the loop as ``update/<name>`` with the target update's index as
the MLflow step (:data:`KEYS`):

* ``loss_first``, ``loss_last`` — the mean minibatch loss of the sub-problem's first and last
  epoch (per-step DQN: its first and last minibatch since the previous copy); ``epochs`` — the
  epochs it ran (fewer than U when ``learn.loss_threshold`` ended it early);
* ``grad_norm`` — the mean total gradient norm of its steps (before ``learn.grad_clip``);
* ``out_min``, ``out_max`` — the signed extremes of P (or Q) on D; ``abs_value`` — mean |V̂(s)|
  on D (V = L_η P for DPN, E_π Q for DQN);
* ``log_pi_a`` — the mean of (1/η)·log π(a|s) over D's stored actions: DPP's preferences of
  the actions it took fall linearly with their action gaps, a runaway falls faster;
* ``greedy_share`` — the share of D whose stored action is the net's greedy one;
* Dueling DPN: ``max_eta_adv`` (max η·A on D: Eq. 17's exp overflows near 88) and
  ``dueling_penalty`` (mean of Eq. 17's penalty term on D);
* ``bellman_error`` (Eq. 18 on D) and, on the task's fixed evaluation set (the same
  transitions for every algorithm: :mod:`dpnlab.eval_set`), ``bellman_error_fixed`` and
  ``bellman_error_fixed_norm`` (divided by mean |V̂(s)| on that set, so that DPN's preferences,
  ≈ 5× a per-step DQN's Q in size, are compared on one scale).
"""

from __future__ import annotations

import torch

from dpnlab import targets
from dpnlab.memory import Batch

KEYS = ("loss_first", "loss_last", "epochs", "grad_norm", "out_min", "out_max", "abs_value", "log_pi_a",
        "greedy_share", "max_eta_adv", "dueling_penalty", "bellman_error", "bellman_error_fixed",
        "bellman_error_fixed_norm", "samples")
PREFIX = "update/"


@torch.no_grad()
def on_memory(agent, data: Batch, out: torch.Tensor) -> dict[str, torch.Tensor]:
    """The value diagnostics on D from θ's outputs ``out`` on D's states (tensors: read once)."""
    actions = data.actions.to(out.device).long()
    probs = agent.policy_probs(out).clamp_min(1e-30)
    log_pi_a = probs.gather(1, actions[:, None]).squeeze(1).log() / agent.eta
    return {"out_min": out.min(), "out_max": out.max(), "abs_value": agent.state_value(out).abs().mean(),
            "log_pi_a": log_pi_a.mean(), "greedy_share": (out.argmax(-1) == actions).float().mean()}


@torch.no_grad()
def dueling_streams(adv: torch.Tensor, eta: float) -> dict[str, torch.Tensor]:
    """Dueling DPN's streams on D: the largest η·A and the mean of Eq. 17's penalty term."""
    return {"max_eta_adv": (eta * adv).max(), "dueling_penalty": targets.dueling_penalty(adv, eta).mean()}


@torch.no_grad()
def fixed_set_error(agent, eval_set: Batch) -> dict[str, torch.Tensor]:
    """Eq. 18 on the fixed evaluation set for the target update about to happen: θ (the net at
    the sub-problem's end) against the sub-problem's θ⁻, raw and divided by mean |V̂_θ(s)|."""
    d = agent.device
    v_s = agent.state_value(agent.outputs(eval_set.obs))
    v_next = agent.state_value(agent.outputs(eval_set.next_obs, agent.target))
    raw = targets.bellman_residual(v_s, eval_set.rewards.to(d), v_next, eval_set.terminated.to(d),
                                   agent.learn.gamma).mean()
    return {"bellman_error_fixed": raw, "bellman_error_fixed_norm": raw / v_s.abs().mean().clamp_min(1e-12)}


def read(stats: dict[str, torch.Tensor | float]) -> dict[str, float]:
    """Tensors to floats with one device sync for the lot."""
    names = [k for k, v in stats.items() if isinstance(v, torch.Tensor)]
    values = torch.stack([stats[k].detach().float().reshape(()) for k in names]).tolist() if names else []
    out = {k: float(v) for k, v in stats.items() if not isinstance(v, torch.Tensor)}
    out.update(zip(names, values))
    return out


def iteration_means(records: list[dict[str, float]]) -> dict[str, float]:
    """Per-iteration means of the fixed-set Bellman errors (the Fig. 7 quantities) over the
    iteration's target updates; empty without any."""
    out = {}
    for key in ("bellman_error_fixed", "bellman_error_fixed_norm"):
        values = [r[key] for r in records if key in r]
        if values:
            out[key] = sum(values) / len(values)
    return out
