"""Teaching signals and value operators: pure functions on batched tensors.

Each equation of the paper (Tsurumine et al., RAS 2019) lives in exactly one function here;
nothing in this module holds state, touches a network or an optimiser. Shapes: ``B`` is the
batch, ``|A|`` the number of actions; ``p``/``q`` are ``(B, |A|)``, ``actions`` are long
``(B,)``, ``rewards`` and ``terminated`` are ``(B,)`` (``terminated`` bool or float).

Termination vs truncation: only ``terminated`` stops bootstrapping. Episodes of dpnlab's
tasks end by truncation (TimeLimit), which still bootstraps: pass ``terminated=False`` there.
"""

from __future__ import annotations

import torch
from torch import Tensor

OPERATORS = ("lse", "boltzmann")


def _not_done(terminated: Tensor, like: Tensor) -> Tensor:
    """1 - terminated as a float tensor of ``like``'s dtype and device."""
    return 1.0 - torch.as_tensor(terminated, device=like.device).to(like.dtype)


def _as_float(x, like: Tensor) -> Tensor:
    return torch.as_tensor(x, device=like.device).to(like.dtype)


def soft_value(p: Tensor, eta: float, operator: str = "lse") -> Tensor:
    """Soft state value of action preferences, per row (last dim = actions).

    ``operator="lse"`` (default, the paper): ``L_eta P(s) = (1/eta) log sum_a exp(eta P(s,a))``,
    the value of Eqs. (10) and (12) (defined under Eq. 12; ``V_pi(s) = L_eta P(s)``, Eq. 15),
    computed with ``torch.logsumexp`` so that large ``eta*|P|`` neither overflows nor loses
    precision. ``operator="boltzmann"``: the Boltzmann softmax average
    ``sum_a softmax(eta P(s,.))(a) * P(s,a)`` that SADPP substitutes for L_eta (Section 3,
    "translated into a Boltzmann softmax operator").

    Both satisfy ``max_a P - log|A|/eta <= value <= max_a P + log|A|/eta`` (lse: >= max;
    boltzmann: <= max) and tend to ``max_a P`` as ``eta -> inf``.
    """
    if operator == "lse":
        return torch.logsumexp(eta * p, dim=-1) / eta
    if operator == "boltzmann":
        return (torch.softmax(eta * p, dim=-1) * p).sum(dim=-1)
    raise ValueError(f"operator: must be one of {OPERATORS}, got {operator!r}")


def policy(p: Tensor, eta: float) -> Tensor:
    """Policy of DPN/DDPN, Eq. (11): ``pi(a|s) = softmax(eta P(s,.))(a)``, per row."""
    return torch.softmax(eta * p, dim=-1)


def dpn_signal(
    p_target_s: Tensor,
    actions: Tensor,
    rewards: Tensor,
    p_target_next: Tensor,
    terminated: Tensor,
    eta: float,
    gamma: float,
    operator: str = "lse",
) -> Tensor:
    """DPN teaching signal, Eq. (13) (the sample form of the DPP operator, Eq. 12):

    ``y = P(s,a;θ⁻) − L_eta P(s;θ⁻) + r + γ·(1 − terminated)·L_eta P(s';θ⁻)``

    with ``p_target_s = P(s,·;θ⁻)`` and ``p_target_next = P(s',·;θ⁻)`` (B, |A|) from the
    target network; ``operator`` selects L_eta or the Boltzmann average (:func:`soft_value`).
    Returns (B,). The loss of Eq. (14) is ``(y − P(s,a;θ))²``.
    """
    p_sa = p_target_s.gather(-1, actions.long().view(-1, 1)).squeeze(-1)
    v_s = soft_value(p_target_s, eta, operator)
    v_next = soft_value(p_target_next, eta, operator)
    r = _as_float(rewards, p_target_s)
    return p_sa - v_s + r + gamma * _not_done(terminated, p_target_s) * v_next


def dqn_signal(q_target_next: Tensor, rewards: Tensor, terminated: Tensor, gamma: float) -> Tensor:
    """DQN target, Eq. (4): ``y = r + γ·(1 − terminated)·max_a' Q(s',a';θ⁻)``, shape (B,).

    A truncated (time-limit) transition has ``terminated = False`` and bootstraps.
    """
    r = _as_float(rewards, q_target_next)
    return r + gamma * _not_done(terminated, q_target_next) * q_target_next.max(dim=-1).values


def dueling_p(v: Tensor, adv: Tensor, eta: float) -> Tensor:
    """Dueling DPN aggregation, Eq. (17), with ``A(s,a) ≙ (1/eta) log pi(a|s)`` (Eq. 16):

    ``P(s,a) = V(s) + A(s,a) − (1/(eta·|A|))·(sum_a' exp(eta·A(s,a')) − 1)``

    The last term penalises ``sum_a' pi(a'|s) = sum_a' exp(eta A) ≠ 1``. ``v``: (B, 1) or (B,);
    ``adv``: (B, |A|). Returns (B, |A|). Note ``exp(eta·A)`` is taken literally (as the paper
    writes it): it overflows if ``eta·A`` exceeds ~88 in float32.
    """
    return v.reshape(-1, 1) + adv - dueling_penalty(adv, eta)[:, None]


def dueling_penalty(adv: Tensor, eta: float) -> Tensor:
    """Eq. (17)'s last term, ``(1/(eta·|A|))·(sum_a' exp(eta·A(s,a')) − 1)``, shape (B,): zero
    when ``exp(eta·A)`` is a distribution (``A`` = (1/eta) log pi), so it pulls A towards one."""
    return (torch.exp(eta * adv).sum(dim=-1) - 1.0) / (eta * adv.shape[-1])


def dueling_q(v: Tensor, adv: Tensor) -> Tensor:
    """Dueling DQN aggregation (Wang et al. 2016, ref. [21]): ``Q = V + A − mean_a A``.

    ``v``: (B, 1) or (B,); ``adv``: (B, |A|). Returns (B, |A|).
    """
    return v.reshape(-1, 1) + adv - adv.mean(dim=-1, keepdim=True)


def bellman_residual(
    v_after_s: Tensor, rewards: Tensor, v_before_next: Tensor, terminated: Tensor, gamma: float
) -> Tensor:
    """Per-transition Bellman residual of Eq. (18):

    ``|V_after(s) − (r + γ·(1 − terminated)·V_before(s'))|``, shape (B,)

    with V from the network after (``v_after_s``) and before (``v_before_next``) an
    iteration's updates (V = L_eta P for DPN/DDPN, E_pi Q for DQN). The Bellman error metric
    is its mean over the transitions in D.
    """
    r = _as_float(rewards, v_after_s)
    return (v_after_s - (r + gamma * _not_done(terminated, v_after_s) * v_before_next)).abs()
