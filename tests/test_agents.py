"""Behaviour of the agents, the memory and the run's checkpoints (DESIGN.md: Algorithms)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dpnlab import targets
from dpnlab.agents import agent_class, dpn, dqn
from dpnlab.config import validate
from dpnlab.memory import Memory
from dpnlab.nets import ImageNet
from dpnlab.seed_run import Run, read_checkpoint

SMALL_OBS = (36, 36, 1)     # the smallest image the Nature torso accepts with a 1x1 output: fast
CPU = torch.device("cpu")


def make_cfg(*overrides: str):
    """The composed and validated config, as ``dpnlab train <overrides>`` would see it."""
    from hydra import compose, initialize_config_module
    with initialize_config_module("dpnlab_conf", version_base=None):
        dcfg = compose("config", overrides=["experiment=smoke", "device=cpu", "threads=1", *overrides])
    return validate(dcfg)


def random_memory(n: int, capacity: int, obs_shape=SMALL_OBS, n_actions: int = 6, seed: int = 0) -> Memory:
    rng = np.random.default_rng(seed)
    mem = Memory(capacity, obs_shape)
    for _ in range(n):
        mem.add(rng.integers(0, 256, obs_shape, dtype=np.uint8), int(rng.integers(n_actions)),
                float(rng.normal()), rng.integers(0, 256, obs_shape, dtype=np.uint8), False)
    return mem


# ------------------------------------------------------------------------------ memory
def test_memory_fifo_keeps_the_newest_E_oldest_first():
    E = 5
    mem = Memory(E, (2, 2, 1))
    for i in range(3):
        mem.add(np.full((2, 2, 1), i, np.uint8), i, float(i), np.full((2, 2, 1), 100 + i, np.uint8), i == 1)
    assert len(mem) == 3
    assert mem.all().actions.tolist() == [0, 1, 2]
    for i in range(3, E + 3):
        mem.add(np.full((2, 2, 1), i, np.uint8), i, float(i), np.full((2, 2, 1), 100 + i, np.uint8), False)
    assert len(mem) == E
    b = mem.all()
    assert b.actions.tolist() == [3, 4, 5, 6, 7]
    assert b.rewards.tolist() == [3.0, 4.0, 5.0, 6.0, 7.0]
    assert [int(o.flatten()[0]) for o in b.obs] == [3, 4, 5, 6, 7]
    assert [int(o.flatten()[0]) for o in b.next_obs] == [103, 104, 105, 106, 107]
    assert b.terminated.tolist() == [0.0] * 5
    assert b.obs.dtype == torch.uint8
    assert mem.all(newest=2).actions.tolist() == [6, 7]
    # sampling only ever returns stored transitions
    s = mem.sample(64, torch.Generator().manual_seed(0))
    assert set(s.actions.tolist()) <= {3, 4, 5, 6, 7}
    assert (s.next_obs[:, 0, 0, 0].long() - s.obs[:, 0, 0, 0].long() == 100).all()


def test_memory_state_dict_roundtrip_after_wrap():
    mem = random_memory(13, capacity=8)
    other = Memory(3, SMALL_OBS)
    other.load_state_dict(mem.state_dict())
    a, b = mem.all(), other.all()
    assert len(other) == 8 and other.capacity == 8
    for x, y in zip((a.obs, a.actions, a.rewards, a.next_obs, a.terminated),
                    (b.obs, b.actions, b.rewards, b.next_obs, b.terminated)):
        assert torch.equal(x, y)
    # and it keeps behaving as a FIFO after the restore
    other.add(np.zeros(SMALL_OBS, np.uint8), 5, 42.0, np.zeros(SMALL_OBS, np.uint8), False)
    assert other.all().rewards[-1].item() == 42.0
    assert torch.equal(other.all().actions[:-1], a.actions[1:])


def test_run_local_memory_is_E_for_dpn():
    run = Run(make_cfg("algo=ddpn", "learn.memory=12"), root=None)
    assert run.memory.capacity == 12
    run.run_episode(0, greedy=False, learn=True, timers={"env": 0.0, "update": 0.0, "losses": [], "unstable": 0})
    run.run_episode(1, greedy=False, learn=True, timers={"env": 0.0, "update": 0.0, "losses": [], "unstable": 0})
    run.run_episode(2, greedy=False, learn=True, timers={"env": 0.0, "update": 0.0, "losses": [], "unstable": 0})
    assert len(run.memory) == 12 and run.state.samples == 15


# ------------------------------------------------------------------------------ UpdatePNetwork
def _params(net):
    return [p.detach().clone() for p in net.parameters()]


@pytest.mark.parametrize("algo", ["dpn", "ddpn", "dqn", "dueling_dqn"])
def test_update_precompute_equals_per_minibatch(algo):
    """Signals for all of D once per target update == recomputed per minibatch (same maths)."""
    # one epoch per sub-problem: 8 Adam steps across a target sync. Longer runs are chaotic at
    # this size (a ~1e-7 difference flips a ReLU now and then and the runs part by ~1e-3; seen at
    # step 17 with fused Adam), which says nothing about the two ways of computing the signals.
    cfg = make_cfg(f"algo={algo}", "learn.batch_size=8", "learn.epochs=1", "learn.update_every=episode",
                   "learn.lr=1e-3")
    mem = random_memory(28, capacity=40)            # 28 = 3 full minibatches and a partial one
    finals, inits = [], []
    for precompute in (True, False):
        Agent = agent_class(cfg.algo.family)
        agent = Agent(cfg, SMALL_OBS, 6, CPU, cfg.total_steps)
        inits.append(_params(agent.net))
        loss = agent.update(mem, n_updates=2, precompute=precompute)
        assert math.isfinite(loss)
        assert agent.grad_steps == 2 * 1 * 4
        finals.append(_params(agent.net))
        # θ⁻ ← θ after the last sub-problem
        for p, q in zip(agent.net.parameters(), agent.target.parameters()):
            assert torch.equal(p, q)
    for a, b in zip(*inits):
        assert torch.equal(a, b)                    # same seed, same start
    moved = max(float((f - i).abs().max()) for f, i in zip(finals[0], inits[0]))
    assert moved > 5e-3                             # it learned something (8 Adam steps at lr 1e-3)
    # equal up to float32 summation order (chunked vs per-minibatch forward passes): ~1e-6,
    # three orders of magnitude below how far the parameters moved
    diff = max(float((a - b).abs().max()) for a, b in zip(*finals))
    assert diff < 2e-5, diff


def test_update_target_is_fixed_within_a_subproblem():
    """Within one sub-problem the signal uses θ⁻ (the target), not the moving θ."""
    cfg = make_cfg("algo=dpn", "learn.batch_size=8", "learn.epochs=2")
    mem = random_memory(16, capacity=16)
    agent = dpn.Agent(cfg, SMALL_OBS, 6, CPU, cfg.total_steps)
    with torch.no_grad():                           # make θ⁻ differ from θ
        for p in agent.target.parameters():
            p.add_(0.05 * torch.randn_like(p))
    y_target = agent.teaching_signal(mem.all())
    p_s, p_next = agent.outputs(mem.all().obs, agent.target), agent.outputs(mem.all().next_obs, agent.target)
    d = mem.all()
    want = targets.dpn_signal(p_s, d.actions, d.rewards, p_next, d.terminated, cfg.eta, cfg.learn.gamma)
    torch.testing.assert_close(y_target, want)
    p_s_online = agent.outputs(d.obs)
    assert not torch.allclose(p_s, p_s_online)


# ------------------------------------------------------------------------------ Bellman error (Eq. 18)
@pytest.mark.parametrize("algo", ["dpn", "ddpn", "dqn_episode"])
def test_bellman_error_is_measured_per_target_update(algo):
    """One entry per θ⁻ ← θ, each |V_θ(s) − (r + γ V_θ⁻(s'))| on D with θ⁻ the sub-problem's
    target (recomputed here by hand from copies of the nets taken before and after)."""
    import copy
    cfg = make_cfg(f"algo={algo}", "learn.batch_size=8", "learn.epochs=2", "learn.lr=1e-3")
    mem = random_memory(16, capacity=16)
    agent = agent_class(cfg.algo.family)(cfg, SMALL_OBS, 6, CPU, cfg.total_steps)
    theta_minus = copy.deepcopy(agent.target)
    agent.update(mem, n_updates=1)
    d = mem.all()
    want = targets.bellman_residual(agent.state_value(agent.outputs(d.obs)), d.rewards,
                                    agent.state_value(agent.outputs(d.next_obs, theta_minus)), d.terminated,
                                    cfg.learn.gamma).mean()
    assert agent.backup_errors == [pytest.approx(float(want), rel=1e-6)]
    agent.update(mem, n_updates=2)
    assert len(agent.backup_errors) == 3 and len(set(agent.backup_errors)) == 3


def test_per_step_dqn_measures_its_bellman_error_at_each_target_copy():
    cfg = make_cfg("algo=dqn", "learn.batch_size=4", "algo.target_every=5")
    mem = random_memory(12, capacity=12)
    agent = dqn.Agent(cfg, SMALL_OBS, 6, CPU, cfg.total_steps)
    for _ in range(12):
        agent.observe()
        agent.learn_step(mem)
    assert len(agent.backup_errors) == 2          # copies at env steps 5 and 10
    assert all(math.isfinite(x) and x > 0 for x in agent.backup_errors)


@pytest.mark.parametrize("algo, logged", [("ddpn", True), ("dqn_episode", True), ("supervised", False),
                                          ("random", False)])
def test_iteration_logs_bellman_errors_only_for_value_learners(tmp_path, algo, logged):
    cfg = make_cfg(f"algo={algo}", "init=demo", "iterations=1")
    run = Run(cfg, root=tmp_path)
    run.initialise()
    m = run.iteration()
    assert ("bellman_error" in m) == logged and ("bellman_error_iter" in m) == logged
    if logged:   # smoke: M=2 episodes × N=1 target update, the demos' init updates not counted
        assert m["bellman_error"] == pytest.approx(np.mean(run.agent.backup_errors))
        assert len(run.agent.backup_errors) == 2


def test_dqn_epsilon_after_demo_init_starts_at_epsilon_end(tmp_path):
    cfg = make_cfg("algo=dqn", "init=demo")
    run = Run(cfg, root=tmp_path)
    assert run.agent.epsilon() == pytest.approx(cfg.algo.epsilon_start)
    run.initialise()
    assert run.agent.epsilon() == pytest.approx(cfg.algo.epsilon_end)


def test_demo_cache_is_keyed_on_env_defaults_and_code(tmp_path):
    import gymnasium as gym

    from dpnlab import demos
    env = gym.make("dpnlab/Reacher-v0", n_dof=2)
    meta = demos.env_meta(env, "dpnlab/Reacher-v0", {"n_dof": 2})
    key = demos.generator_key(env)
    assert key["args"]["zero_pose"] == "+y" and key["args"]["demo_expert_prob"] == 0.5
    other = gym.make("dpnlab/Reacher-v0", n_dof=2, demo_expert_prob=0.9)
    a = demos.cache_path(tmp_path, meta, 20, 5, 0, key)
    assert a == demos.cache_path(tmp_path, meta, 20, 5, 0, demos.generator_key(env))
    assert a != demos.cache_path(tmp_path, meta, 20, 5, 0, demos.generator_key(other))   # same meta, other default
    assert a != demos.cache_path(tmp_path, meta, 20, 5, 0, {**key, "code": "0" * 12})       # other code


# ------------------------------------------------------------------------------ policies
def test_dpn_policy_probs_is_softmax_eta_p():
    cfg = make_cfg("algo=dpn", "eta=2.5")
    agent = dpn.Agent(cfg, SMALL_OBS, 5, CPU, cfg.total_steps)
    out = torch.tensor([[0.1, -0.3, 0.7, 0.0, 0.2], [1.0, 1.0, 1.0, 1.0, -2.0]], dtype=torch.float64)
    e = np.exp(2.5 * out.numpy())
    np.testing.assert_allclose(agent.policy_probs(out).numpy(), e / e.sum(1, keepdims=True), atol=1e-12)
    # the value read from the net is L_eta P
    np.testing.assert_allclose(agent.state_value(out).numpy(), np.log(e.sum(1)) / 2.5, atol=1e-12)


def test_dpn_act_samples_from_softmax_and_greedy_is_argmax():
    cfg = make_cfg("algo=dpn", "eta=1.5")
    agent = dpn.Agent(cfg, SMALL_OBS, 5, CPU, cfg.total_steps)
    with torch.no_grad():                         # a policy that does not depend on the image
        for p in agent.net.parameters():
            p.zero_()
        agent.net.out[2].bias.copy_(torch.tensor([0.0, 1.0, -1.0, 0.5, 2.0]))
    obs = np.zeros(SMALL_OBS, np.uint8)
    want = torch.softmax(1.5 * torch.tensor([0.0, 1.0, -1.0, 0.5, 2.0]), 0).numpy()
    n = 3000
    counts = np.bincount([agent.act(obs) for _ in range(n)], minlength=5) / n
    np.testing.assert_allclose(counts, want, atol=0.03)
    assert agent.act(obs, greedy=True) == 4


def test_dqn_epsilon_linear_over_half_the_budget():
    cfg = make_cfg("algo=dqn")
    assert cfg.algo.epsilon_start == 1.0 and cfg.algo.epsilon_end == 0.05 and cfg.algo.epsilon_fraction == 0.5
    total = 400
    agent = dqn.Agent(cfg, SMALL_OBS, 6, CPU, total)
    expect = {0: 1.0, total // 4: 1.0 - 0.95 / 2, total // 2: 0.05, 3 * total // 4: 0.05, total: 0.05}
    for steps, eps in expect.items():
        agent.env_steps = steps
        assert agent.epsilon() == pytest.approx(eps, abs=1e-12), steps
    agent.env_steps = 0
    agent.observe(total // 8)
    assert agent.epsilon() == pytest.approx(1.0 - 0.95 / 4)


def test_run_gives_dqn_the_runs_sample_budget():
    cfg = make_cfg("algo=dqn")
    run = Run(cfg, root=None)
    assert run.agent.total_steps == cfg.iterations * cfg.learn.episodes * cfg.learn.steps == 20


@pytest.mark.parametrize("steps", [0, 100, 200])
def test_dqn_epsilon_greedy_policy_probs(steps):
    cfg = make_cfg("algo=dqn")
    agent = dqn.Agent(cfg, SMALL_OBS, 6, CPU, 400)
    agent.env_steps = steps
    eps = agent.epsilon()
    out = torch.tensor([[0.1, 0.9, -0.2, 0.3, 0.0, 0.5], [2.0, -1.0, 0.0, 0.0, 1.0, 1.5]])
    pi = agent.policy_probs(out)
    torch.testing.assert_close(pi.sum(-1), torch.ones(2))
    for row, best in zip(pi, (1, 0)):
        assert row[best].item() == pytest.approx(1 - eps + eps / 6)
        others = [row[a].item() for a in range(6) if a != best]
        assert others == pytest.approx([eps / 6] * 5)
    # V = E_pi Q under that policy
    torch.testing.assert_close(agent.state_value(out), (pi * out).sum(-1))


def test_dqn_act_explores_then_exploits():
    cfg = make_cfg("algo=dqn")
    agent = dqn.Agent(cfg, SMALL_OBS, 6, CPU, 400)
    obs = np.random.default_rng(0).integers(0, 256, SMALL_OBS, dtype=np.uint8)
    best = agent.act(obs, greedy=True)
    agent.env_steps = 0                       # ε = 1: uniform
    acts = np.bincount([agent.act(obs) for _ in range(1200)], minlength=6) / 1200
    np.testing.assert_allclose(acts, 1 / 6, atol=0.05)
    agent.env_steps = 400                     # ε = 0.05
    share = np.mean([agent.act(obs) == best for _ in range(1000)])
    assert share == pytest.approx(1 - 0.05 + 0.05 / 6, abs=0.03)


# ------------------------------------------------------------------------------ heads
@pytest.mark.parametrize("algo, head",
                         [("dqn", "q"), ("dueling_dqn", "dueling_q"), ("dpn", "p"), ("ddpn", "dueling_p")])
def test_algo_selects_its_head(algo, head):
    cfg = make_cfg(f"algo={algo}")
    agent = agent_class(cfg.algo.family)(cfg, SMALL_OBS, 6, CPU, cfg.total_steps)
    assert agent.net.head == head
    assert isinstance(agent, dpn.Agent) == algo.endswith("dpn")


@pytest.mark.parametrize("eta", [0.5, 1.0, 3.0])
def test_dueling_p_head_is_eq_17(eta):
    torch.manual_seed(0)
    net = ImageNet(SMALL_OBS, 7, "dueling_p", eta)
    obs = torch.randint(0, 256, (4, *SMALL_OBS), dtype=torch.uint8)
    with torch.no_grad():
        z = net.torso(obs)
        v = net.value(z).double().numpy()          # (4, 1)
        adv = net.advantage(z).double().numpy()    # (4, 7)
        out = net(obs).double().numpy()
    # Eq. 17: P = V + A − (1/(η|A|)) (Σ_a' exp(η A(s,a')) − 1)
    want = v + adv - (np.exp(eta * adv).sum(1, keepdims=True) - 1.0) / (eta * 7)
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(net(obs), targets.dueling_p(net.value(z), net.advantage(z), eta))
    # the penalty is a per-state shift: the policy softmax(ηP) equals softmax(ηA)
    pi_p = torch.softmax(eta * torch.from_numpy(out), -1)
    pi_a = torch.softmax(eta * torch.from_numpy(adv), -1)
    torch.testing.assert_close(pi_p, pi_a, atol=1e-5, rtol=1e-4)


def test_dueling_q_head():
    torch.manual_seed(1)
    net = ImageNet(SMALL_OBS, 5, "dueling_q")
    obs = torch.randint(0, 256, (3, *SMALL_OBS), dtype=torch.uint8)
    with torch.no_grad():
        z = net.torso(obs)
        v, adv, out = net.value(z), net.advantage(z), net(obs)
    torch.testing.assert_close(out, v + adv - adv.mean(-1, keepdim=True))
    torch.testing.assert_close(out.mean(-1), v[:, 0])


# ------------------------------------------------------------------------------ checkpoints
@pytest.mark.parametrize("algo, init", [("ddpn", "none"), ("dqn", "demo")])
def test_checkpoint_restores_the_whole_run(tmp_path, algo, init):
    cfg = make_cfg(f"algo={algo}", f"init={init}", "iterations=3")
    a = Run(cfg, root=tmp_path)
    a.initialise()
    a.iteration()
    path = a.save_checkpoint(tmp_path / "ck" / "checkpoint.pt", run_id="rid")
    assert path.is_file() and not list(path.parent.glob("*.tmp"))

    b = Run(cfg, root=tmp_path)
    state = read_checkpoint(path)                   # what resume reads: torch.load(weights_only=True)
    assert state["run_id"] == "rid"
    b.load_checkpoint(state)
    for p, q in zip(a.agent.net.state_dict().values(), b.agent.net.state_dict().values()):
        assert torch.equal(p, q)
    for p, q in zip(a.agent.target.state_dict().values(), b.agent.target.state_dict().values()):
        assert torch.equal(p, q)
    ma, mb = a.memory.all(), b.memory.all()
    assert len(b.memory) == len(a.memory) == 10 + (20 if init == "demo" else 0)
    for x, y in zip((ma.obs, ma.actions, ma.rewards, ma.next_obs), (mb.obs, mb.actions, mb.rewards, mb.next_obs)):
        assert torch.equal(x, y)
    assert b.state.iteration == 1 and b.state.samples == 10 and b.state.episodes == 2
    assert b.agent.env_steps == a.agent.env_steps and b.agent.grad_steps == a.agent.grad_steps

    # a fresh run differs from the checkpointed one (the test can fail) ...
    c = Run(cfg, root=tmp_path)
    assert any(not torch.equal(p, q) for p, q in zip(a.agent.net.parameters(), c.agent.net.parameters()))
    # ... and the restored run continues exactly like the original
    keys = ("train/avg_reward", "eval/avg_reward", "loss", "bellman_error_iter", "policy_kl", "entropy")
    ra, rb = a.iteration(), b.iteration()
    for k in keys:
        assert ra[k] == pytest.approx(rb[k], rel=1e-5, abs=1e-7), k
    for p, q in zip(a.agent.net.parameters(), b.agent.net.parameters()):
        torch.testing.assert_close(p, q, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("algo,reused_passes", [("dpn", 5), ("ddpn", 5), ("dqn_episode", 4)])
def test_update_reuses_its_passes_over_D_with_the_same_numbers(algo, reused_passes, monkeypatch):
    """UpdatePNetwork (N=2) passes over D with θ⁻ once for the signals and Eq. 18's backup
    together, and θ's pass at a sub-problem's end serves as the next θ⁻'s: DPN 2N+1 passes
    instead of 4N, DQN 2N instead of 3N. The numbers are exactly those of recomputing every
    pass (same nets, same inputs, same chunks): weights, loss and backup errors bit for bit."""
    from dpnlab import metrics
    cfg = make_cfg(f"algo={algo}", "learn.batch_size=8", "learn.epochs=2", "learn.target_updates=2")
    mem = random_memory(20, capacity=20)
    A = agent_class(cfg.algo.family)
    reused, fresh = A(cfg, SMALL_OBS, 6, CPU, cfg.total_steps), A(cfg, SMALL_OBS, 6, CPU, cfg.total_steps)
    calls = {"n": 0}
    outputs = dqn.Agent.outputs

    def counted(self, obs, net=None):
        calls["n"] += 1
        return outputs(self, obs, net)
    monkeypatch.setattr(dqn.Agent, "outputs", counted)
    measured = dpn.Agent.measured_outputs

    def counted_streams(self, obs):   # DDPN's end-of-sub-problem pass goes through its streams
        calls["n"] += self.net.head == "dueling_p"
        return measured(self, obs)
    monkeypatch.setattr(dpn.Agent, "measured_outputs", counted_streams)
    loss_reused = reused.update(mem, 2)
    assert calls["n"] == reused_passes
    signal = A.teaching_signal
    monkeypatch.setattr(A, "teaching_signal", lambda self, batch, out=None, next_out=None: signal(self, batch))
    backup = metrics.backup_error
    monkeypatch.setattr(dqn, "backup_error", lambda agent, old, data, out=None, old_next=None: backup(agent, old, data))
    loss_fresh = fresh.update(mem, 2)     # every signal and backup computes its own passes
    assert loss_reused == loss_fresh and reused.backup_errors == fresh.backup_errors
    for p, q in zip([*reused.net.parameters(), *reused.target.parameters()],
                    [*fresh.net.parameters(), *fresh.target.parameters()]):
        assert torch.equal(p, q)
