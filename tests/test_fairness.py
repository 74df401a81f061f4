"""Fair baselines and the outcomes the paper reports.

* per-step DQN copies θ⁻ once per iteration of samples (M·T) on every task, and a budget that
  would never copy it is refused before any work;
* the `_episode` DQNs differ from DPN in the target only (same loss, same schedule and budget);
* each episode's outcome (its last step) is logged per iteration, train and greedy eval;
* a seed that diverges while *acting* ends alone, the other equals its single run.
"""

from __future__ import annotations

import pytest
import torch
from conftest import error_lines, run_cli, run_count

from dpnlab.config import compose
from dpnlab.errors import Diverged
from dpnlab.jobs.group_job import seed_config
from dpnlab.metrics import episode_outcome, outcome_metrics
from dpnlab.seed_run import Run
from dpnlab.seeds.group import Group

BASE = ["experiment=smoke", "device=cpu", "threads=1", "learn.epochs=3", "iterations=2"]

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("task,every", [("reacher", 150), ("handkerchief", 150), ("tshirt", 40)])
def test_dqn_copies_its_target_once_per_iteration_of_samples(task, every):
    for algo in ("dqn", "dueling_dqn"):
        cfg = compose([f"task={task}", f"algo={algo}"])
        assert cfg.algo.target_every == every == cfg.learn.episodes * cfg.learn.steps
        assert cfg.total_steps // cfg.algo.target_every == cfg.iterations   # one copy per iteration
    assert compose([f"task={task}", "algo=dqn", "algo.target_every=7"]).algo.target_every == 7


def test_per_step_dqn_logs_a_bellman_error_every_iteration(tmp_path):
    """experiment=smoke (M·T = 10 samples an iteration, 20 in all): with the old constant 150
    θ⁻ was never copied and no bellman_error was logged."""
    cfg = compose([*BASE, "algo=dqn"])
    run = Run(cfg, tmp_path)
    initial = [p.clone() for p in run.agent.target.parameters()]
    for _ in range(cfg.iterations):
        metrics = run.iteration()
        assert metrics["bellman_error"] > 0
        # the copy is due at the iteration's last sample: θ⁻ is θ at the end of every iteration
        for p, q in zip(run.agent.net.parameters(), run.agent.target.parameters()):
            assert torch.equal(p, q)
    assert any(not torch.equal(p, q) for p, q in zip(initial, run.agent.target.parameters()))


def test_a_copy_that_is_due_before_the_first_minibatch_is_not_skipped(tmp_path):
    """target_every below batch_size: the copy (and its backup error) still happens."""
    cfg = compose([*BASE, "algo=dqn", "algo.target_every=5", "learn.batch_size=8"])
    run = Run(cfg, tmp_path)
    run.iteration()
    assert run.agent.env_steps == 10
    assert run.state.history[0]["bellman_error"] > 0


def test_a_budget_without_any_target_copy_is_refused(tmp_path):
    proc = run_cli(["train", "experiment=smoke", "algo=dqn", "algo.target_every=21"], tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = error_lines(proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("dpnlab: error: algo.target_every:"), lines
    assert "20 samples" in lines[0] and "no target copy" in lines[0]
    db = tmp_path / "runs" / "mlflow.db"
    assert not db.exists() or run_count(db) == 0


@pytest.mark.parametrize("baseline,dpn", [("dqn_episode", "dpn"), ("dueling_dqn_episode", "ddpn")])
@pytest.mark.parametrize("task", ["reacher", "tshirt"])
def test_the_episode_baseline_differs_from_dpn_in_the_target_only(baseline, dpn, task):
    a, b = compose([f"task={task}", f"algo={baseline}"]), compose([f"task={task}", f"algo={dpn}"])
    assert a.learn == b.learn                       # schedule, N, U, D, batch, lr, ...
    assert a.algo.loss == b.algo.loss == "mse"      # Eq. 14's squared error (was: huber)
    assert a.algo.dueling == b.algo.dueling
    assert a.algo.family == "dqn" and b.algo.family == "dpn"   # Eq. 4 vs Eq. 13: the difference
    assert compose([f"task={task}", "algo=dqn"]).algo.loss == "huber"   # per-step DQN keeps Nature DQN's


def test_episode_outcome_reads_the_last_step():
    info = {"is_success": True, "distance": 0.25, "ee": (1.0, 2.0), "unstable": False}
    assert episode_outcome(-0.5, info) == {"final_reward": -0.5, "success": 1.0, "final_distance": 0.25}
    assert episode_outcome(0.75, {"flipped": 0.8125, "is_success": False}) == \
        {"final_reward": 0.75, "success": 0.0, "flipped": 0.8125}
    assert episode_outcome(1.0, {"fold_stage": 3}) == {"final_reward": 1.0, "fold_stage": 3.0}


def test_outcome_metrics_average_over_the_iterations_episodes():
    eps = [{"final_reward": -1.0, "success": 0.0, "final_distance": 0.5},
           {"final_reward": 0.5, "success": 1.0, "final_distance": 0.1},
           {"final_reward": 0.0, "success": 1.0}]                       # a measure one episode lacks
    assert outcome_metrics("eval", eps) == pytest.approx(
        {"eval/final_reward": -0.5 / 3, "eval/success": 2 / 3})
    assert outcome_metrics("train", []) == {}


def test_reacher_iterations_log_the_outcomes_of_their_episodes(tmp_path):
    cfg = compose([*BASE, "algo=ddpn"])
    run = Run(cfg, tmp_path)
    m = run.iteration()
    for phase in ("train", "eval"):
        assert 0.0 <= m[f"{phase}/success"] <= 1.0
        assert m[f"{phase}/final_distance"] >= 0
        assert m[f"{phase}/final_reward"] <= 0     # the reacher's reward is minus a distance
    # the greedy eval episode is the one the agent would replay: its last step's reward
    # is minus its final distance (the reacher's reward, tasks/reacher.py)
    assert m["eval/final_reward"] == pytest.approx(-m["eval/final_distance"])


@pytest.mark.parametrize("greedy", [False, True])
def test_a_seed_that_diverges_while_acting_stops_alone(greedy, tmp_path):
    """Diverged from ``agent.act`` (DDPN at large η: exp(η·A) overflows on a state not in D),
    in a training episode or in the greedy evaluation: that seed ends, the other goes on and
    equals its single run."""
    cfg = compose([*BASE, "algo=ddpn", "seeds=[0,1]", "learn.stack=off"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    group = Group(runs)
    act = runs[1].agent.act

    def poisoned(obs, greedy_now=False, **kw):
        if greedy_now == greedy:
            raise Diverged("non-finite action preferences while acting")
        return act(obs, greedy_now, **kw)

    runs[1].agent.act = lambda obs, greedy=False: poisoned(obs, greedy)
    outs = [group.iteration() for _ in range(cfg.iterations)]
    assert isinstance(outs[0][1], Diverged) and outs[0][1].iteration == 1
    assert "while acting" in outs[0][1].reason
    assert group.alive == [True, False] and set(outs[1]) == {0}
    ref = Run(seed_config(cfg, 0), tmp_path)
    want = [ref.iteration() for _ in range(cfg.iterations)]
    for got, exp in zip([o[0] for o in outs], want):
        assert {k: v for k, v in got.items() if not k.startswith("time/")} == \
               {k: v for k, v in exp.items() if not k.startswith("time/")}


def test_a_group_in_worker_processes_closes_the_envs_it_does_not_step(tmp_path):
    """The parent-side env of each seed (built for the spaces and the demonstrations) is closed
    once the workers step their own: a cloth env holds a simulation and an EGL context."""
    cfg = compose([*BASE, "algo=ddpn", "seeds=[0,1]"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    closed = []
    for k, r in enumerate(runs):
        r.env.close = lambda k=k: closed.append(k)
    group = Group(runs, processes=True)
    try:
        assert closed == [0, 1]
        assert not isinstance(group.iteration()[0], Diverged)   # the workers' envs step on
    finally:
        group.close()
    in_process = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    kept = []
    for r in in_process:
        r.env.close = lambda: kept.append(1)
    same = Group(in_process, processes=False)
    assert kept == []                                           # stepped in-process: kept open
    same.close()
    assert kept == [1, 1]                                       # ... until the group closes
