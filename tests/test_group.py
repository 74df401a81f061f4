"""Seeds trained together (``seeds=[...]``, dpnlab/seeds/group.py): each seed of a group
learns exactly what it learns alone, a diverged seed stops alone, and a 2-seed group's MLflow
runs and checkpoints are complete and resume after ``kill -9``.

The reference is always the single run of the same seed (``Run.iteration``): same episodes,
same acting, same updates. Stacked updates use other kernels (a vmapped pass), so parameters
agree to float tolerance; rewards of the episodes, which depend on the actions only, agree
exactly as long as no greedy argmax sits on a float tie.
"""

from __future__ import annotations

import copy
import json
import math
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from conftest import cli_env, dpnlab_command, run_cli, run_count
from mlflow.tracking import MlflowClient
from test_cli import run_inproc

from dpnlab.config import compose
from dpnlab.errors import Diverged
from dpnlab.jobs.group_job import seed_config
from dpnlab.seed_run import Run
from dpnlab.seeds import precision
from dpnlab.seeds.group import Group

TOL = 3e-5          # max |θ_group − θ_single| (tests/test_stacked.py: under a third of one Adam step)
BASE = ["experiment=smoke", "device=cpu", "threads=1", "learn.epochs=3", "iterations=2"]


pytestmark = pytest.mark.usefixtures("one_thread")   # conftest: the cores are shared; repeatable kernels


def _single(cfg, seed: int, root: Path) -> tuple[Run, list[dict]]:
    run = Run(seed_config(cfg, seed), root)
    run.initialise()
    return run, [run.iteration() for _ in range(cfg.iterations)]


def _max_diff(a: torch.nn.Module, b: torch.nn.Module) -> float:
    with torch.no_grad():
        return max(float((p - q).abs().max()) for p, q in zip(a.parameters(), b.parameters()))


@pytest.mark.parametrize("algo,stack", [("ddpn", "vmap"), ("dpn", "grouped"), ("dqn_episode", "vmap")])
@pytest.mark.parametrize("init", ["none", "demo"])
def test_group_equals_single_runs(algo, stack, init, tmp_path):
    cfg = compose([*BASE, f"algo={algo}", f"init={init}", "seeds=[0,1]", f"learn.stack={stack}"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    group = Group(runs)
    assert group.stacked is not None                 # the stacked update is what is under test
    assert not group.initialise()
    outs = [group.iteration() for _ in range(cfg.iterations)]
    for k, seed in enumerate(cfg.seeds):
        ref, ref_hist = _single(cfg, seed, tmp_path)
        got = [o[k] for o in outs]
        assert [m["train/avg_reward"] for m in got] == [m["train/avg_reward"] for m in ref_hist]
        assert [m["eval/avg_reward"] for m in got] == [m["eval/avg_reward"] for m in ref_hist]
        for key in ("loss", "bellman_error"):
            assert [m[key] for m in got] == pytest.approx([m[key] for m in ref_hist], rel=1e-3, abs=1e-5), key
        assert _max_diff(runs[k].agent.net, ref.agent.net) < TOL
        assert _max_diff(runs[k].agent.target, ref.agent.target) < TOL
        assert runs[k].state.samples == ref.state.samples and runs[k].state.episodes == ref.state.episodes
        assert runs[k].agent.grad_steps == ref.agent.grad_steps
    # the seeds learned different things (they are not one run twice)
    assert _max_diff(runs[0].agent.net, runs[1].agent.net) > 1e-3


@pytest.mark.parametrize("algo", ["dqn", "ddpn"])
def test_unstacked_group_equals_single_runs_exactly(algo, tmp_path):
    """DQN's per-step schedule is never stacked, nor is any update under learn.stack=auto on a
    CPU in fp32 (measured faster seed by seed): the group runs each seed's own update in turn."""
    cfg = compose([*BASE, f"algo={algo}", "seeds=[3,4]"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    group = Group(runs)
    assert group.stacked is None
    outs = [group.iteration() for _ in range(cfg.iterations)]
    for k, seed in enumerate(cfg.seeds):
        ref, ref_hist = _single(cfg, seed, tmp_path)
        for got, want in zip([o[k] for o in outs], ref_hist):
            assert {key: v for key, v in got.items() if not key.startswith("time/")} == \
                   {key: v for key, v in want.items() if not key.startswith("time/")}
        assert _max_diff(runs[k].agent.net, ref.agent.net) == 0.0


def test_a_diverged_seed_stops_alone(tmp_path):
    """Seed 1's D is poisoned after the first iteration: its next update diverges; seed 0 goes on,
    exactly as it runs alone (the masked stacked update leaves it untouched)."""
    cfg = compose([*BASE, "algo=ddpn", "seeds=[0,1]", "iterations=3", "learn.stack=vmap"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    group = Group(runs)
    assert group.stacked is not None
    first = group.iteration()
    assert all(not isinstance(v, Diverged) for v in first.values())
    runs[1].memory.rewards[:] = math.inf
    second = group.iteration()
    frozen = copy.deepcopy(runs[1].agent.net)      # NaN by now, as a single run's net would be
    assert isinstance(second[1], Diverged) and second[1].iteration == 2
    assert "non-finite" in second[1].reason
    assert not isinstance(second[0], Diverged)
    assert group.alive == [True, False]
    third = group.iteration()
    assert set(third) == {0}                                    # the diverged seed takes no more part
    for p, q in zip(runs[1].agent.net.parameters(), frozen.parameters()):   # and is never stepped again
        torch.testing.assert_close(p, q, rtol=0, atol=0, equal_nan=True)
    ref, ref_hist = _single(cfg, 0, tmp_path)
    assert [third[0]["train/avg_reward"]] == [ref_hist[2]["train/avg_reward"]]
    assert _max_diff(runs[0].agent.net, ref.agent.net) < TOL


def test_bf16_group_learns_like_fp32(tmp_path, monkeypatch):
    """learn.precision=bf16: autocast network passes, fp32 weights; the same episodes are
    collected while the greedy actions agree, and the weights stay close to the fp32 ones.

    The CPU-flag guard (a speed policy, tested in test_precision) is lifted here: torch's CPU
    autocast computes bf16 on any x86 CPU, natively or emulated, so the numbers are the same
    and the test runs on CI machines without AMX-BF16/AVX512-BF16."""
    monkeypatch.setattr(precision, "cpu_has_bf16", lambda: True)
    cfg = compose([*BASE, "algo=ddpn", "seeds=[0,1]", "learn.precision=bf16"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    assert runs[0].precision == "bf16"
    group = Group(runs, precision="bf16")
    outs = [group.iteration() for _ in range(cfg.iterations)]
    assert all(math.isfinite(o[k]["loss"]) for o in outs for k in (0, 1))
    fp32 = compose([*BASE, "algo=ddpn", "seeds=[0,1]"])
    for k, seed in enumerate(cfg.seeds):
        ref, _ = _single(fp32, seed, tmp_path)
        start = Run(seed_config(fp32, seed), tmp_path).agent.net
        moved = _l2(ref.agent.net, start)
        assert moved > 0
        assert 0.0 < _l2(runs[k].agent.net, ref.agent.net) < 0.2 * moved   # bf16 differs, slightly
        assert next(runs[k].agent.net.parameters()).dtype == torch.float32


def _l2(a: torch.nn.Module, b: torch.nn.Module) -> float:
    with torch.no_grad():
        return float(sum(((p - q) ** 2).sum() for p, q in zip(a.parameters(), b.parameters())) ** 0.5)


def test_bf16_is_refused_where_there_is_no_stacked_update(tmp_path):
    from dpnlab.errors import ConfigError
    cfg = compose([*BASE, "algo=dqn", "learn.precision=bf16"])
    with pytest.raises(ConfigError, match=r"learn.precision: bf16 .*update_every=step"):
        Run(cfg, tmp_path)
    assert Run(compose([*BASE, "algo=dqn", "learn.precision=auto"]), tmp_path).precision == "fp32"


def test_bf16_with_stack_off_is_one_line_exit_2_and_no_run(tmp_path):
    proc = run_cli(["train", "experiment=smoke", "seeds=[0,1]", "learn.precision=bf16", "learn.stack=off"],
                   cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == ["dpnlab: error: learn.stack: off leaves no stacked pass for bf16 "
                                                "autocast to run in (use learn.stack=auto|grouped|vmap, or "
                                                "learn.precision=fp32)"]
    assert not (tmp_path / "runs" / "mlflow.db").exists() or run_count(tmp_path / "runs" / "mlflow.db") == 0


def test_bad_seeds_are_one_line_exit_2(tmp_path):
    for value, text in (("[]", "seeds: an empty list"), ("[1,1]", "seeds: seed 1 appears twice"),
                        ("[-1]", "seeds: must be in [0, 2**32 - 1]")):
        proc = run_cli(["train", "experiment=smoke", f"seeds={value}"], cwd=tmp_path)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.strip().splitlines() == [f"dpnlab: error: {proc.stderr.split('error: ')[1].strip()}"]
        assert text in proc.stderr
    assert not (tmp_path / "runs" / "mlflow.db").exists()


# ------------------------------------------------------------------------------ the CLI, MLflow, resume
def _group_runs(cwd: Path, experiment: str) -> dict[int, object]:
    c = MlflowClient(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")
    runs = c.search_runs([c.get_experiment_by_name(experiment).experiment_id])
    return {int(r.data.params["seed"]): r for r in runs}


def _steps(cwd: Path, run) -> list[int]:
    c = MlflowClient(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")
    return sorted(m.step for m in c.get_metric_history(run.info.run_id, "train/avg_reward"))


def _iterations_in(ckpt: Path) -> int:
    try:
        return int(torch.load(ckpt, weights_only=True)["loop"]["iteration"])
    except Exception:
        return -1


def test_two_seed_group_runs_and_checkpoints_complete_and_resume_after_kill_9(tmp_path, capsys):
    """The killed group and its resume are processes of their own; the uninterrupted reference and
    the resume of the finished group run in this process (the same code, without seconds of imports)."""
    args = ["train", "experiment=smoke", "seeds=[0,1]", "iterations=3", "learn.epochs=4", "threads=1"]
    ref = run_inproc([*args, "tracking.experiment=ref", "hydra.run.dir=runs/ref"], tmp_path, capsys)
    assert ref.returncode == 0, ref.stderr[-2000:]
    ref_runs = _group_runs(tmp_path, "ref")
    assert set(ref_runs) == {0, 1}
    meta = json.loads((tmp_path / "runs" / "ref" / "group.json").read_text())
    for seed, r in ref_runs.items():
        assert r.info.status == "FINISHED"
        assert r.data.tags["group"] == meta["group"] and r.data.tags["group_seeds"] == "0,1"
        assert r.data.params["seeds"] == "None"                 # each seed is an ordinary run
        assert _steps(tmp_path, r) == [10, 20, 30]
        seed_dir = tmp_path / "runs" / "ref" / f"seed{seed}"
        assert Path(r.data.tags["out_dir"]) == seed_dir.resolve()
        assert _iterations_in(seed_dir / "checkpoint.pt") == 3
        assert json.loads((seed_dir / "summary.json").read_text())["status"] == "finished"
    assert json.loads((tmp_path / "runs" / "ref" / "summary.json").read_text())["status"] == "finished"

    job = tmp_path / "runs" / "k"
    proc = subprocess.Popen([*dpnlab_command(), *args, "tracking.experiment=killed", "hydra.run.dir=runs/k"],
                            cwd=tmp_path, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 400
    while _iterations_in(job / "seed1" / "checkpoint.pt") < 1:     # both seeds one iteration in
        assert proc.poll() is None and time.monotonic() < deadline, "group ended before it could be killed"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert {r.info.status for r in _group_runs(tmp_path, "killed").values()} == {"RUNNING"}

    res = run_cli(["train", "resume=runs/k"], cwd=tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    got = _group_runs(tmp_path, "killed")
    for seed in (0, 1):
        assert got[seed].info.status == "FINISHED"
        assert _steps(tmp_path, got[seed]) == [10, 20, 30]              # no step missing, none twice
        for key in ("train/avg_reward", "eval/avg_reward"):
            assert got[seed].data.metrics[key] == ref_runs[seed].data.metrics[key], (seed, key)
    again = run_inproc(["train", "resume=runs/k"], tmp_path, capsys)
    assert again.returncode == 0 and "already finished" in again.stdout


@pytest.mark.slow   # ≈ 1 min of CPU (two spawned workers import torch and build MuJoCo cloth)
def test_cloth_group_steps_its_envs_in_worker_processes_and_equals_single_runs(tmp_path):
    """The handkerchief (≈0.3 s a step): a group's envs run one per spawned worker (EGL in each),
    and each seed still collects exactly the episodes it collects alone."""
    cfg = compose(["task=handkerchief", *BASE, "algo=ddpn", "seeds=[0,1]", "iterations=1",
                   "learn.episodes=1", "learn.steps=3", "learn.memory=8", "learn.batch_size=4"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    group = Group(runs)
    try:
        assert group.envs.processes                         # auto: cloth envs get a process each
        out = group.iteration()
    finally:
        group.close()
    for k, seed in enumerate(cfg.seeds):
        _, ref_hist = _single(cfg, seed, tmp_path)
        assert out[k]["train/avg_reward"] == ref_hist[0]["train/avg_reward"]
        assert out[k]["eval/avg_reward"] == ref_hist[0]["eval/avg_reward"]
        assert runs[k].state.samples == 3


@pytest.mark.parametrize("algo,init", [("ddpn", "demo"), ("dqn_episode", "none")])
def test_seeds_updated_side_by_side_equal_one_thread_single_runs(algo, init, tmp_path):
    """threads=2 on a CPU: learn.parallel_seeds=auto updates the two seeds at once, one torch
    thread each (dpnlab.seeds.threads.SeedThreads). Each seed computes exactly what a single run with
    threads=1 does — every metric, every weight — and the main thread keeps its two threads."""
    cfg = compose([*BASE, f"algo={algo}", f"init={init}", "seeds=[0,1]", "threads=2"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    group = Group(runs)
    assert group.stacked is None and group.threads is not None and group.threads.n == 2
    try:
        assert not group.initialise()
        outs = [group.iteration() for _ in range(cfg.iterations)]
        assert torch.get_num_threads() == 2
    finally:
        group.close()
    one = compose([*BASE, f"algo={algo}", f"init={init}", "seeds=[0,1]", "threads=1"])
    for k, seed in enumerate(cfg.seeds):
        ref, ref_hist = _single(one, seed, tmp_path)
        assert runs[k].init_loss == ref.init_loss or (math.isnan(ref.init_loss) and math.isnan(runs[k].init_loss))
        for got, want in zip([o[k] for o in outs], ref_hist):
            assert {key: v for key, v in got.items() if not key.startswith("time/")} == \
                   {key: v for key, v in want.items() if not key.startswith("time/")}
        assert _max_diff(runs[k].agent.net, ref.agent.net) == 0.0
        assert _max_diff(runs[k].agent.target, ref.agent.target) == 0.0


def test_a_diverged_seed_stops_alone_side_by_side(tmp_path):
    """The side-by-side path reports a seed's divergence as the seed-by-seed path does: that seed
    alone, the other's update completed and equal to its single run."""
    cfg = compose([*BASE, "algo=ddpn", "seeds=[0,1]", "iterations=2", "threads=2"])
    runs = [Run(seed_config(cfg, s), tmp_path) for s in cfg.seeds]
    group = Group(runs)
    try:
        group.iteration()
        runs[1].memory.rewards[:] = math.inf
        second = group.iteration()
    finally:
        group.close()
    assert isinstance(second[1], Diverged) and "non-finite" in second[1].reason
    assert not isinstance(second[0], Diverged) and group.alive == [True, False]
    ref, _ = _single(compose([*BASE, "algo=ddpn", "iterations=2", "threads=1"]), 0, tmp_path)
    assert _max_diff(runs[0].agent.net, ref.agent.net) == 0.0


def test_parallel_seeds_choice():
    """auto: min(S, threads) on a CPU when the update is seed by seed; 1 when it is stacked or
    on CUDA; a number is capped at S. A bad value is one line naming the key."""
    from dpnlab.errors import ConfigError
    from dpnlab.seeds.precision import resolve_parallel
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_parallel("auto", cpu, 4, 2, False) == 2
    assert resolve_parallel("auto", cpu, 1, 2, False) == 1
    assert resolve_parallel("auto", cpu, 4, 1, False) == 1
    assert resolve_parallel("auto", cpu, 4, 2, True) == 1
    assert resolve_parallel("auto", cuda, 4, 2, False) == 1
    assert resolve_parallel("3", cpu, 2, 1, False) == 2
    assert resolve_parallel("1", cpu, 4, 2, False) == 1
    with pytest.raises(ConfigError, match="learn.parallel_seeds"):
        compose(["learn.parallel_seeds=0"])
    with pytest.raises(ConfigError, match="learn.parallel_seeds"):
        compose(["learn.parallel_seeds=two"])
