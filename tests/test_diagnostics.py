"""The runaway diagnostics per target update and Eq. 18 on the fixed evaluation set
(``dpnlab.diagnostics``, ``dpnlab.eval_set``): hand-computed values, then every value-based
learner and schedule logging them to MLflow in a real smoke sweep."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from dpnlab import diagnostics, targets
from dpnlab.memory import Batch
from tests.conftest import run_cli

LEARNERS = ("dqn", "dueling_dqn", "dqn_episode", "dueling_dqn_episode", "dpn", "ddpn")


def test_dueling_penalty_by_hand():
    # exp(A) over two actions = 1 + 2 = 3 at η = 1: (3 − 1) / (1·2) = 1
    adv = torch.tensor([[0.0, math.log(2.0)]])
    assert targets.dueling_penalty(adv, 1.0).tolist() == pytest.approx([1.0])
    # η = 2, A = (1/η) log π for π = (0.25, 0.75): the penalty vanishes
    adv = torch.tensor([[math.log(0.25) / 2, math.log(0.75) / 2]])
    assert targets.dueling_penalty(adv, 2.0).tolist() == pytest.approx([0.0], abs=1e-7)
    v = torch.tensor([0.5])
    assert targets.dueling_p(v, adv, 2.0)[0].tolist() == pytest.approx((0.5 + adv[0]).tolist())


def _dpn_stub(eta: float = 1.0):
    """The agent surface the diagnostics read: DPN's policy and value."""
    return SimpleNamespace(eta=eta, device=torch.device("cpu"), learn=SimpleNamespace(gamma=0.5),
                           policy_probs=lambda out: targets.policy(out, eta),
                           state_value=lambda out: targets.soft_value(out, eta))


def _batch(actions, rewards=None, n=2) -> Batch:
    obs = torch.arange(n, dtype=torch.uint8).reshape(n, 1, 1, 1)
    rewards = torch.tensor(rewards if rewards is not None else [0.0] * n)
    return Batch(obs, torch.tensor(actions), rewards, obs + 10, torch.zeros(n))


def test_on_memory_by_hand():
    out = torch.tensor([[1.0, 2.0], [3.0, 0.0]])
    got = diagnostics.read(diagnostics.on_memory(_dpn_stub(), _batch([1, 1]), out))
    lse1, lse2 = 2 + math.log1p(math.exp(-1)), 3 + math.log1p(math.exp(-3))
    assert got["out_min"] == 0.0 and got["out_max"] == 3.0
    assert got["greedy_share"] == 0.5                       # argmax (1, 0) against stored (1, 1)
    assert got["log_pi_a"] == pytest.approx(((2 - lse1) + (0 - lse2)) / 2, rel=1e-6)
    assert got["abs_value"] == pytest.approx((lse1 + lse2) / 2, rel=1e-6)
    # η = 2: (1/η)·log π, and V = (1/η)·logsumexp(η P)
    got2 = diagnostics.read(diagnostics.on_memory(_dpn_stub(2.0), _batch([0, 0]), out))
    lp = [(2 * 1 - math.log(math.exp(2) + math.exp(4))) / 2, (2 * 3 - math.log(math.exp(6) + 1)) / 2]
    assert got2["log_pi_a"] == pytest.approx(sum(lp) / 2, rel=1e-6)


def test_fixed_set_error_by_hand():
    """Eq. 18 on the set: |V_θ(s) − (r + γ V_θ⁻(s'))|, raw and over mean |V_θ(s)|."""
    stub = _dpn_stub()
    values = {"net": torch.tensor([[0.0, 0.0], [1.0, 1.0]]), "target": torch.tensor([[2.0, 2.0], [4.0, 4.0]])}
    stub.target = "target"
    stub.outputs = lambda obs, net=None: values["target" if net == "target" else "net"]
    got = diagnostics.read(diagnostics.fixed_set_error(stub, _batch([0, 1], rewards=[1.0, -1.0])))
    ln2 = math.log(2.0)
    v_s = [ln2, 1 + ln2]                    # L_1 of (0, 0) and (1, 1)
    v_next = [2 + ln2, 4 + ln2]
    raw = (abs(v_s[0] - (1.0 + 0.5 * v_next[0])) + abs(v_s[1] - (-1.0 + 0.5 * v_next[1]))) / 2
    assert got["bellman_error_fixed"] == pytest.approx(raw, rel=1e-6)
    assert got["bellman_error_fixed_norm"] == pytest.approx(raw / ((v_s[0] + v_s[1]) / 2), rel=1e-6)


def test_iteration_means_average_the_target_updates():
    recs = [{"bellman_error_fixed": 1.0, "bellman_error_fixed_norm": 0.1}, {"bellman_error_fixed": 3.0,
                                                                            "bellman_error_fixed_norm": 0.3}]
    assert diagnostics.iteration_means(recs) == pytest.approx({"bellman_error_fixed": 2.0,
                                                               "bellman_error_fixed_norm": 0.2})
    assert diagnostics.iteration_means([{"loss_first": 1.0}]) == {}


@pytest.fixture(scope="module")
def smoke_store(tmp_path_factory):
    """One smoke sweep over every value-based learner and both DQN schedules."""
    cwd = tmp_path_factory.mktemp("diag")
    res = run_cli(["sweep", "experiment=smoke", f"algo={','.join(LEARNERS)}", "threads=1"], cwd, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    from mlflow.tracking import MlflowClient
    client = MlflowClient(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")
    exp = client.get_experiment_by_name("smoke")
    runs = {r.data.params["algo.name"]: r for r in client.search_runs([exp.experiment_id])
            if "algo.name" in r.data.params}          # not the sweep's parent run
    return client, runs, cwd


@pytest.mark.parametrize("algo", LEARNERS)
def test_every_learner_logs_the_diagnostics(smoke_store, algo):
    client, runs, _ = smoke_store
    run = runs[algo]
    keys = set(run.data.metrics)
    per_step = algo in ("dqn", "dueling_dqn")
    expected = {"loss_first", "loss_last", "grad_norm", "out_min", "out_max", "abs_value", "log_pi_a",
                "greedy_share", "bellman_error", "bellman_error_fixed", "bellman_error_fixed_norm", "samples"}
    if not per_step:
        expected.add("epochs")           # the per-step schedule has no epochs
    if algo == "ddpn":
        expected |= {"max_eta_adv", "dueling_penalty"}
    assert {diagnostics.PREFIX + k for k in expected} <= keys
    assert {"bellman_error_fixed", "bellman_error_fixed_norm"} <= keys     # per iteration, for Fig. 7
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "update/out_max")]
    # one value per target update, numbered from 1: the smoke preset's 2 iterations of 2 episodes
    # make 4 sub-problems (N=1 per episode); per-step DQN copies once per M·T = 10 samples: 2
    assert steps == list(range(1, (2 if per_step else 4) + 1))
    hist = client.get_metric_history(run.info.run_id, "update/out_min")
    highs = client.get_metric_history(run.info.run_id, "update/out_max")
    assert all(lo.value <= hi.value for lo, hi in zip(hist, highs))
    if not per_step:
        epochs = {m.value for m in client.get_metric_history(run.info.run_id, "update/epochs")}
        assert epochs == {2.0}            # U = 2, no loss threshold


def test_the_fixed_set_is_the_same_for_every_learner(smoke_store):
    """Recorded once with its own seed, whatever the run's seed and algorithm: one cache file
    for the six learners, of E transitions (learn.eval_set = -1 resolves to the smoke's E = 40)."""
    _, runs, cwd = smoke_store
    assert {r.data.params.get("learn.eval_set") for r in runs.values()} == {"40"}
    files = sorted(cwd.rglob("eval_sets/*.npz"))
    assert len(files) == 1, files
    import numpy as np
    with np.load(files[0]) as f:
        assert f["actions"].shape == (40,)


def test_the_report_draws_each_seed_per_target_update():
    """updates.png: max(|min P|, |max P|) per target update, one line per seed, the diverged seed too."""
    import pandas as pd

    from dpnlab.reporting.plots import draw_updates
    runs = pd.DataFrame({"run_id": ["a", "b"], "state": ["finished", "diverged"], "task": "reacher", "n_dof": 5,
                         "algo": "dpn", "init": "none", "eta": 1.0, "variant": "", "seed": [0, 1]})
    rows = []
    for rid, lo, hi in (("a", [-1.0, -3.0], [2.0, 2.5]), ("b", [-5.0, -50.0], [4.0, 400.0])):
        for step, (mn, mx) in enumerate(zip(lo, hi), start=1):
            rows += [(rid, "update/out_min", step, mn), (rid, "update/out_max", step, mx),
                     (rid, "update/loss_last", step, 0.1 * step), (rid, "update/bellman_error_fixed_norm", step, 0.5)]
    metrics = pd.DataFrame(rows, columns=["run_id", "key", "step", "value"])
    fig = draw_updates(runs, metrics)
    size = fig.axes[0].get_lines()
    assert [list(line.get_ydata()) for line in size] == [[2.0, 3.0], [5.0, 400.0]]
    assert [line.get_linestyle() for line in size] == ["-", ":"]          # the diverged seed dotted
    assert list(fig.axes[1].get_lines()[0].get_ydata()) == pytest.approx([0.1, 0.2])


def test_iterations_are_counted_on_samples_never_on_target_update_indices():
    """update/ series are logged at the target update's index (1, 2, ...): they must not become
    iterations of their own, or a run of 8 iterations with 80 target updates reads as 88."""
    import pandas as pd

    from dpnlab.reporting.aggregate import common_last, history, with_iterations
    rows = [("a", "train/avg_reward", s, -1.0) for s in (150, 300)]
    rows += [("a", "update/out_max", i, float(i)) for i in range(1, 21)]
    rows += [("a", "bellman_error_fixed_norm", s, 0.5) for s in (150, 300)]
    m = with_iterations(pd.DataFrame(rows, columns=["run_id", "key", "step", "value"]))
    assert common_last(history(m, "train/avg_reward", ["a"])) == 2
    assert history(m, "bellman_error_fixed_norm", ["a"])["iteration"].tolist() == [1, 2]
    assert m.loc[m["key"] == "update/out_max", "iteration"].isna().all()
