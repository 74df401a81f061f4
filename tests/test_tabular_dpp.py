"""Tabular check: dpnlab's UpdatePNetwork reproduces exact DPP (paper Eq. 12) on a known MDP.

Set-up. A random 4-state, 3-action MDP whose transition probabilities are multiples of 1/4.
Local memory D holds, for every (s, a), four transitions whose next states occur in
proportion to P(s'|s, a): the mean of the DPN teaching signal (Eq. 13) over the transitions
of one (s, a) cell is then *exactly* the expectation in the DPP operator (Eq. 12). The
"network" is a one-hot state encoding through a bias-free ``Linear(n_states, n_actions)``, so
P̂(s, ·; θ) is a table, and least squares on D sets each cell to the mean of its signals.

We drive the real :meth:`dpnlab.agents.dpn.Agent.update` (its ``teaching_signal`` →
:func:`dpnlab.targets.dpn_signal` with θ⁻, its ``descend``, its ``sync_target``): an Agent is
built as usual, then its ``net``/``target``/``optim`` are replaced by the table, and the
observations in :class:`dpnlab.memory.Memory` are one-hot uint8 vectors. Full-batch plain SGD
with lr 4.5 contracts every cell towards its mean by a factor 1/4 per epoch (see
``_contraction``), so 20 epochs solve each sub-problem to ~1e-12 relative error.

Exact DPP runs in numpy/float64 in this file:
    Ψ_{t+1}(s,a) = Ψ_t(s,a) − L_η Ψ_t(s) + r(s,a) + γ Σ_s' P(s'|s,a) L_η Ψ_t(s'),
    L_η Ψ(s) = (1/η) logsumexp(η Ψ(s,·)).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from dpnlab import targets
from dpnlab.agents import dpn
from dpnlab.config import Config
from dpnlab.memory import Memory

N_STATES, N_ACTIONS, PER_CELL = 4, 3, 4   # 4 transitions per (s, a): probabilities in quarters
GAMMA = 0.9
MDP_SEED = 137   # chosen so the optimal policy differs from the myopic argmax_a r(s, a) in 3 of 4 states
EPOCHS = 20
BATCH = N_STATES * N_ACTIONS * PER_CELL   # 48: full batch
LR = 4.5


def _contraction(lr: float) -> float:
    """Per-epoch factor of |W − mean| under full-batch SGD on mean((y − W[s,a])²):
    grad of one cell = (2·PER_CELL/BATCH)·(W − mean)."""
    return abs(1.0 - lr * 2 * PER_CELL / BATCH)


# ----------------------------------------------------------------------------- the MDP
def make_mdp(seed: int = MDP_SEED):
    rng = np.random.default_rng(seed)
    counts = np.stack([[rng.multinomial(PER_CELL, rng.dirichlet(np.ones(N_STATES))) for _ in range(N_ACTIONS)]
                       for _ in range(N_STATES)])                       # (S, A, S'), each row sums to 4
    P = counts / PER_CELL
    r = rng.integers(-16, 17, size=(N_STATES, N_ACTIONS)) / 16.0        # exact in float32 (memory stores f32)
    return counts, P, r


def lse(psi: np.ndarray, eta: float) -> np.ndarray:
    """L_η Ψ(s) = (1/η) logsumexp(η Ψ(s,·)), stably (max shifted out)."""
    m = psi.max(axis=1)
    return m + np.log(np.exp(eta * (psi - m[:, None])).sum(axis=1)) / eta


def dpp_step(psi: np.ndarray, P: np.ndarray, r: np.ndarray, eta: float, gamma: float = GAMMA) -> np.ndarray:
    """Exact DPP, Eq. 12."""
    v = lse(psi, eta)
    return psi - v[:, None] + r + gamma * P @ v


def value_iteration(P: np.ndarray, r: np.ndarray, gamma: float = GAMMA) -> np.ndarray:
    V = np.zeros(N_STATES)
    for _ in range(3000):
        Q = r + gamma * P @ V
        V = Q.max(axis=1)
    return r + gamma * P @ V


# ----------------------------------------------------------------------------- the tabular agent
class OneHotTable(nn.Module):
    """P̂(s,·;θ) = onehot(s) @ Wᵀ: a table, float64. Accepts Memory's uint8 observations."""

    def __init__(self, init: torch.Tensor):
        super().__init__()
        self.lin = nn.Linear(N_STATES, N_ACTIONS, bias=False).double()
        with torch.no_grad():
            self.lin.weight.copy_(init.T)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.lin(obs.reshape(obs.shape[0], -1).double())

    def table(self) -> np.ndarray:
        return self.lin.weight.detach().T.numpy().copy()   # (S, A)


def make_agent(eta: float, psi0: np.ndarray) -> dpn.Agent:
    cfg = Config()
    cfg.eta = eta
    cfg.seed = 0
    cfg.algo.name, cfg.algo.family, cfg.algo.dueling = "dpn", "dpn", False
    cfg.algo.operator, cfg.algo.loss = "lse", "mse"
    cfg.learn.gamma, cfg.learn.epochs, cfg.learn.batch_size, cfg.learn.loss_threshold = GAMMA, EPOCHS, BATCH, 0.0
    # the real agent (built on a small image shape), then the table swapped in
    agent = dpn.Agent(cfg, (36, 36, 1), N_ACTIONS, torch.device("cpu"), total_steps=1000)
    agent.net = OneHotTable(torch.from_numpy(psi0))
    agent.target = OneHotTable(torch.from_numpy(psi0)).requires_grad_(False)
    agent.optim = torch.optim.SGD(agent.net.parameters(), lr=LR)
    return agent


def make_memory(counts: np.ndarray, r: np.ndarray) -> Memory:
    """D: per (s, a), one transition per quarter of probability mass, in shuffled order."""
    rows = []
    for s in range(N_STATES):
        for a in range(N_ACTIONS):
            for s2 in range(N_STATES):
                rows += [(s, a, s2)] * int(counts[s, a, s2])
    order = np.random.default_rng(1).permutation(len(rows))
    mem = Memory(len(rows), (N_STATES,))
    eye = np.eye(N_STATES, dtype=np.uint8)
    for i in order:
        s, a, s2 = rows[i]
        mem.add(eye[s], a, r[s, a], eye[s2], False)
    return mem


@pytest.fixture(scope="module")
def mdp():
    counts, P, r = make_mdp()
    assert (counts.sum(axis=2) == PER_CELL).all()
    Q = value_iteration(P, r)
    top2 = np.sort(Q, axis=1)[:, -2:]
    assert (top2[:, 1] - top2[:, 0]).min() > 0.2, "the fixture MDP should have a clear optimal action per state"
    assert (Q.argmax(1) != r.argmax(1)).sum() >= 2, "the optimal policy should not be the myopic one"
    return counts, P, r, Q


def test_contraction_factor_is_one_quarter():
    assert _contraction(LR) == pytest.approx(0.25)
    assert _contraction(LR) ** EPOCHS < 1e-11


def test_memory_signal_means_are_exact_dpp(mdp):
    """The teaching signals of dpn_signal over D, averaged per cell, equal Eq. 12 exactly."""
    counts, P, r, _ = mdp
    psi = np.random.default_rng(3).normal(size=(N_STATES, N_ACTIONS))
    mem = make_memory(counts, r)
    d = mem.all()
    s = d.obs.double().argmax(1)
    s2 = d.next_obs.double().argmax(1)
    table = torch.from_numpy(psi)
    y = targets.dpn_signal(table[s], d.actions, d.rewards, table[s2], d.terminated, 1.0, GAMMA).numpy()
    means = np.zeros((N_STATES, N_ACTIONS))
    np.add.at(means, (s.numpy(), d.actions.numpy()), y / PER_CELL)
    np.testing.assert_allclose(means, dpp_step(psi, P, r, 1.0), atol=1e-12)


@pytest.mark.parametrize("eta", [1.0, 5.0])
def test_update_pnetwork_reproduces_exact_dpp(mdp, eta):
    counts, P, r, Q = mdp
    psi0 = np.random.default_rng(11).uniform(-0.5, 0.5, size=(N_STATES, N_ACTIONS))
    agent = make_agent(eta, psi0)
    mem = make_memory(counts, r)

    # several single sub-problems: each is one DPP iterate
    psi = psi0.copy()
    for t in range(8):
        psi = dpp_step(psi, P, r, eta)
        loss = agent.update(mem, n_updates=1)
        learned = agent.net.table()
        np.testing.assert_allclose(learned, psi, atol=1e-4, err_msg=f"sub-problem {t + 1}, eta={eta}")
        # θ⁻ ← θ after the sub-problem
        np.testing.assert_array_equal(agent.target.table(), learned)
        assert np.isfinite(loss)
    # the table moved away from where it started: the comparison above is not trivially equal
    assert np.abs(agent.net.table() - psi0).max() > 0.5

    # then N = 92 sub-problems in one UpdatePNetwork(θ, θ⁻, D, N) call
    n_more = 92
    for _ in range(n_more):
        psi = dpp_step(psi, P, r, eta)
    agent.update(mem, n_updates=n_more)
    learned = agent.net.table()
    np.testing.assert_allclose(learned, psi, atol=1e-4 * max(1.0, np.abs(psi).max()))

    # DPP's greedy policy is the optimal one, and pi = softmax(eta Ψ) concentrates on it
    optimal = Q.argmax(1)
    np.testing.assert_array_equal(learned.argmax(1), optimal)
    pi = agent.policy_probs(torch.from_numpy(learned)).numpy()
    np.testing.assert_allclose(pi.sum(1), 1.0, atol=1e-12)
    assert pi[np.arange(N_STATES), optimal].min() > 0.999
    # L_η Ψ approaches V* (the soft value of DPP converges to the optimal value; exact DPP is 2e-4 off at t=100)
    np.testing.assert_allclose(lse(learned, eta), Q.max(1), atol=1e-3)


def test_wrong_operator_does_not_match(mdp):
    """The check can fail: the Boltzmann operator (SADPP) gives other iterates than Eq. 12."""
    counts, P, r, _ = mdp
    psi0 = np.random.default_rng(11).uniform(-0.5, 0.5, size=(N_STATES, N_ACTIONS))
    agent = make_agent(1.0, psi0)
    agent.algo.operator = "boltzmann"
    mem = make_memory(counts, r)
    agent.update(mem, n_updates=3)
    psi = psi0
    for _ in range(3):
        psi = dpp_step(psi, P, r, 1.0)
    assert np.abs(agent.net.table() - psi).max() > 1e-2
