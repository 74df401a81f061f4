"""dpnlab.targets against hand-computed values (paper Eqs. 4, 9-13, 17, 18)."""

import math

import pytest
import torch

from dpnlab import targets as T

LN2, LN3, LN4 = math.log(2.0), math.log(3.0), math.log(4.0)


def t(*rows, dtype=torch.float64):
    return torch.tensor(rows, dtype=dtype)


# ---- soft_value (L_eta, Eq. 10/12) and the Boltzmann operator -------------------------------
def test_lse_hand_values():
    # eta=1: log(e^0 + e^ln3) = ln 4 ; eta=2, p=[0,0]: (1/2) log 2
    p = t([0.0, LN3], [0.0, 0.0])
    assert T.soft_value(p[:1], 1.0).item() == pytest.approx(LN4, abs=1e-12)
    assert T.soft_value(p[1:], 2.0).item() == pytest.approx(0.5 * LN2, abs=1e-12)
    # default operator is lse; rows are independent
    v = T.soft_value(p, 1.0)
    assert v.shape == (2,)
    assert v.tolist() == pytest.approx([LN4, LN2], abs=1e-12)
    # eta=0.5, p=[2 ln 2, 0, 0] -> 2 * log(2 + 1 + 1) = 2 ln 4
    assert T.soft_value(t([2 * LN2, 0.0, 0.0]), 0.5).item() == pytest.approx(2 * LN4, abs=1e-12)


def test_boltzmann_hand_values():
    # eta=1, p=[0, ln3]: weights [1/4, 3/4] -> value 3/4 ln 3
    p = t([0.0, LN3])
    assert T.soft_value(p, 1.0, operator="boltzmann").item() == pytest.approx(0.75 * LN3, abs=1e-12)
    # eta=1, p=[1, 2, 3]: sum p e^p / sum e^p
    e = [math.exp(1), math.exp(2), math.exp(3)]
    want = (1 * e[0] + 2 * e[1] + 3 * e[2]) / sum(e)
    got = T.soft_value(t([1.0, 2.0, 3.0]), 1.0, operator="boltzmann").item()
    assert got == pytest.approx(want, abs=1e-12)
    assert got == pytest.approx(2.5752103826044, abs=1e-9)


def test_unknown_operator():
    with pytest.raises(ValueError, match="operator"):
        T.soft_value(t([0.0, 1.0]), 1.0, operator="mellowmax")


@pytest.mark.parametrize("operator", ["lse", "boltzmann"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_stable_at_large_eta_and_p(operator, dtype):
    eta = 20.0
    p = torch.tensor([[1000.0, 999.0, -1000.0, 0.0], [-1000.0, -1001.5, -999.0, -1000.0]], dtype=dtype)
    v = T.soft_value(p, eta, operator=operator)
    assert torch.isfinite(v).all()
    mx = p.max(-1).values
    bound = math.log(p.shape[-1]) / eta
    if operator == "lse":
        assert (v >= mx - 1e-3).all() and (v <= mx + bound + 1e-3).all()
        # exact: max + (1/eta) log(1 + e^{-20}) for row 0
        assert v[0].item() == pytest.approx(1000.0 + math.log1p(math.exp(-20.0)) / 20.0, abs=1e-3)
    else:
        assert (v <= mx + 1e-3).all() and (v >= mx - bound - 1e-3).all()
    # policy stays finite and normalised too
    pi = T.policy(p, eta)
    assert torch.isfinite(pi).all()
    assert pi.sum(-1).tolist() == pytest.approx([1.0, 1.0], abs=1e-5)


@pytest.mark.parametrize("operator", ["lse", "boltzmann"])
def test_large_eta_approaches_max(operator):
    p = t([0.3, -1.0, 0.1], [2.0, 2.5, -3.0])
    v = T.soft_value(p, 1e4, operator=operator)
    assert v.tolist() == pytest.approx([0.3, 2.5], abs=1e-3)
    # and the gap shrinks with eta
    gaps = [(T.soft_value(p, eta, operator) - p.max(-1).values).abs().max().item() for eta in (1, 10, 100)]
    assert gaps[0] > gaps[1] > gaps[2]


# ---- policy (Eq. 11) --------------------------------------------------------------------------
def test_policy_hand_values():
    pi = T.policy(t([0.0, LN3], [LN2, LN2]), 1.0)
    assert pi.tolist()[0] == pytest.approx([0.25, 0.75], abs=1e-12)
    assert pi.tolist()[1] == pytest.approx([0.5, 0.5], abs=1e-12)
    pi2 = T.policy(t([0.0, LN3 / 2]), 2.0)  # eta*p = [0, ln3]
    assert pi2.tolist()[0] == pytest.approx([0.25, 0.75], abs=1e-12)
    assert T.policy(torch.randn(7, 11), 0.7).sum(-1).tolist() == pytest.approx([1.0] * 7, abs=1e-6)


# ---- DPN teaching signal (Eq. 13) -----------------------------------------------------------
def test_dpn_signal_two_rows():
    eta, gamma = 1.0, 0.9
    p_s = t([0.0, LN3], [LN2, LN2])  # L: ln4 ; ln2 + ln2 = ln4
    p_next = t([0.0, 0.0], [LN3, 0.0])  # L: ln2 ; ln4
    actions = torch.tensor([1, 0])
    rewards = t(0.5, -1.0)
    terminated = torch.tensor([False, True])
    y = T.dpn_signal(p_s, actions, rewards, p_next, terminated, eta, gamma)
    want0 = LN3 - LN4 + 0.5 + 0.9 * LN2  # bootstraps
    want1 = LN2 - (2 * LN2) + (-1.0)  # terminated: no bootstrap (ln2 - ln4 - 1)
    assert y.shape == (2,)
    assert y.tolist() == pytest.approx([want0, want1], abs=1e-12)
    # the same batch with float terminated flags
    y2 = T.dpn_signal(p_s, actions, rewards, p_next, t(0.0, 1.0), eta, gamma)
    assert y2.tolist() == pytest.approx([want0, want1], abs=1e-12)


def test_dpn_signal_eta_and_boltzmann():
    eta, gamma = 2.0, 0.5
    p_s = t([0.0, LN3 / 2])  # eta*p = [0, ln3] -> L = ln4/2 ; boltzmann = 3/4 * ln3/2
    p_next = t([0.0, 0.0])  # L = ln2/2 ; boltzmann = 0
    a, r, d = torch.tensor([0]), t(1.0), torch.tensor([False])
    y = T.dpn_signal(p_s, a, r, p_next, d, eta, gamma)
    assert y.item() == pytest.approx(0.0 - LN4 / 2 + 1.0 + 0.5 * LN2 / 2, abs=1e-12)
    yb = T.dpn_signal(p_s, a, r, p_next, d, eta, gamma, operator="boltzmann")
    assert yb.item() == pytest.approx(0.0 - 0.75 * LN3 / 2 + 1.0 + 0.0, abs=1e-12)


# ---- DQN target (Eq. 4): terminated vs truncated --------------------------------------------
def test_dqn_signal_terminated_vs_truncated():
    q_next = t([1.0, 3.0, -2.0], [1.0, 3.0, -2.0], [-5.0, -4.0, -6.0])
    rewards = t(0.5, 0.5, 1.0)
    # row 0 terminated: r only; row 1 the same transition truncated by the time limit
    # (terminated False): bootstraps; row 2 bootstraps on a negative max
    terminated = torch.tensor([True, False, False])
    y = T.dqn_signal(q_next, rewards, terminated, 0.99)
    assert y.tolist() == pytest.approx([0.5, 0.5 + 0.99 * 3.0, 1.0 + 0.99 * -4.0], abs=1e-12)


# ---- Dueling heads ----------------------------------------------------------------------------
def test_dueling_p_hand_values():
    # eta=1, |A|=2, A = [0, ln(1/2)]: sum exp(A) = 1.5 -> penalty (1.5-1)/(1*2) = 0.25
    v = t([2.0])  # (B,1)
    adv = t([0.0, -LN2])
    p = T.dueling_p(v, adv, 1.0)
    assert p.tolist()[0] == pytest.approx([2.0 - 0.25, 2.0 - LN2 - 0.25], abs=1e-12)
    # eta=2, |A|=3, A = (1/2) log pi with pi = [.5, .25, .25] sums to 1 -> no penalty
    adv2 = 0.5 * torch.log(t([0.5, 0.25, 0.25]))
    p2 = T.dueling_p(t(1.0), adv2, 2.0)  # v of shape (B,)
    assert p2.tolist()[0] == pytest.approx((1.0 + adv2[0]).tolist(), abs=1e-12)
    # eta=2, |A|=2, A = [0, 0]: sum exp = 2 -> penalty (2-1)/(2*2) = 0.25
    p3 = T.dueling_p(t([0.0], [-1.0]), t([0.0, 0.0], [0.0, 0.0]), 2.0)
    assert p3.tolist() == [pytest.approx([-0.25, -0.25]), pytest.approx([-1.25, -1.25])]


def test_dueling_q_hand_values():
    q = T.dueling_q(t([1.0], [0.0]), t([1.0, 2.0, 3.0], [0.0, 0.0, 3.0]))
    assert q.tolist()[0] == pytest.approx([0.0, 1.0, 2.0])
    assert q.tolist()[1] == pytest.approx([-1.0, -1.0, 2.0])
    q1 = T.dueling_q(t(1.0, 0.0), t([1.0, 2.0, 3.0], [0.0, 0.0, 3.0]))  # v shape (B,)
    assert torch.equal(q, q1)


# ---- Bellman residual (Eq. 18) ---------------------------------------------------------------
def test_bellman_residual_hand_values():
    v_after = t(1.0, 2.0, -1.0)
    r = t(0.5, 1.0, 0.0)
    v_before_next = t(1.0, 4.0, 2.0)
    term = torch.tensor([False, True, False])
    got = T.bellman_residual(v_after, r, v_before_next, term, 0.5)
    # |1 - (0.5 + 0.5)| = 0 ; |2 - 1| = 1 (terminated) ; |-1 - (0 + 1)| = 2
    assert got.tolist() == pytest.approx([0.0, 1.0, 2.0], abs=1e-12)
