"""SeedEnvs: S envs stepped in lockstep, in-process or one spawned worker each.

Worker processes are spawned, so each pool costs an interpreter start per env; most pools use
``functools.partial(gym.make, ...)`` (the child imports gymnasium and the env package only), one
the lead's real ``functools.partial(dpnlab.envs.make_env, cfg)`` (the child imports dpnlab.envs,
torch included: the slow start). References are always built with ``dpnlab.envs.make_env``.
"""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import numpy as np
import pytest

from dpnlab.seeds.envs import EnvWorkerError, SeedEnvs, wants_processes

REACHER = functools.partial(gym.make, "dpnlab_tasks:dpnlab/Reacher-v0", n_dof=5,
                            max_episode_steps=6, disable_env_checker=True)
ACTIONS = [3, 7, 0, 9, 1, 4, 2, 8, 5, 6]  # fixed sequence (5-DOF: 10 actions)


def same(a, b) -> bool:
    """Bit-identical: arrays by value and dtype, floats by ==, containers recursively."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and np.array_equal(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    return type(a) is type(b) and a == b


def direct(env_fn, seed: int, actions) -> tuple[np.ndarray, list]:
    """Reference: one env stepped by hand."""
    env = env_fn()
    try:
        obs, _ = env.reset(seed=seed)
        return obs.copy(), [env.step(a) for a in actions]
    finally:
        env.close()


def drive(envs: SeedEnvs, seeds, schedule):
    """Reset with ``seeds``, then step by ``schedule`` (a list of per-env action lists)."""
    first = [o.copy() for o in envs.reset(seeds)]
    return first, [envs.step(acts) for acts in schedule]


def check_against_direct(envs: SeedEnvs, env_fn, seeds, schedule):
    first, results = drive(envs, seeds, schedule)
    for i, seed in enumerate(seeds):
        mine = [acts[i] for acts in schedule]
        ref_obs, ref_steps = direct(env_fn, seed, [a for a in mine if a is not None])
        assert same(first[i], ref_obs), f"env {i}: reset obs differ"
        got = [r[i] for r in results]
        assert all(g is None for g, a in zip(got, mine) if a is None), f"env {i}: None action gave a result"
        got = [g for g, a in zip(got, mine) if a is not None]
        assert len(got) == len(ref_steps)
        for t, (g, r) in enumerate(zip(got, ref_steps)):
            assert same(g, r), f"env {i}, step {t}: {g[1:]} != {r[1:]}"
    return results


# env 1 sits out steps 1 and 3 (its env must stay untouched: its later steps match a
# reference that never saw them); env 0 runs to truncation (T=6) and then sits out
REACHER_SCHEDULE = [[ACTIONS[t], None if t in (1, 3) else ACTIONS[-1 - t]] for t in range(6)]
REACHER_SCHEDULE += [[None, ACTIONS[t]] for t in range(2)]


def test_in_process_matches_direct_reacher():
    with SeedEnvs([REACHER, REACHER], processes=False) as envs:
        assert envs.n == 2 and envs.processes is False
        check_against_direct(envs, REACHER, [3, 4], REACHER_SCHEDULE)
        assert envs.step([None, None]) == [None, None]
        # after the episode: a new reset(seed) makes it identical to a fresh env again
        check_against_direct(envs, REACHER, [11, 12], REACHER_SCHEDULE[:3])
        assert envs.seconds > 0


def test_processes_match_direct_reacher():
    envs = SeedEnvs([REACHER] * 3, processes=True)
    try:
        assert envs.n == 3 and envs.processes is True
        assert "dpnlab/Reacher-v0" in envs.names[0]
        schedule = [acts + [ACTIONS[t % 10]] for t, acts in enumerate(REACHER_SCHEDULE)]
        check_against_direct(envs, REACHER, [3, 4, 5], schedule)
        assert envs.step([None, None, None]) == [None, None, None]
        check_against_direct(envs, REACHER, [11, 12, 13], [[1, 2, 3], [4, None, 6]])
        s = envs.seconds
        envs.step([0, 0, 0])
        assert envs.seconds > s > 0
    finally:
        envs.close()


@pytest.fixture(scope="module")
def cloth_cfg():
    from dpnlab.config import compose

    return compose(["task=handkerchief", "threads=1", "learn.steps=3"])


def test_wants_processes(cloth_cfg):
    from dpnlab.config import compose
    from dpnlab.envs import make_env

    reacher = make_env(compose(["task=reacher", "threads=1"]))
    cloth = make_env(cloth_cfg)
    try:
        assert wants_processes(reacher) is False
        assert wants_processes(cloth) is True
        assert wants_processes(cloth.unwrapped) is True
    finally:
        reacher.close()
        cloth.close()


def cloth_fn(cfg):
    """``dpnlab.envs.make_env(cfg)`` without importing torch in the worker: the same gym.make."""
    return functools.partial(gym.make, "dpnlab_tasks:" + cfg.task.env_id, max_episode_steps=cfg.learn.steps,
                             disable_env_checker=True, **cfg.task.kwargs)


def test_cloth_in_process_and_processes_match_direct(cloth_cfg):
    from dpnlab.envs import make_env

    ref = functools.partial(make_env, cloth_cfg)
    with SeedEnvs([ref], processes=False) as envs:
        check_against_direct(envs, ref, [7], [[5], [2]])
    fn = cloth_fn(cloth_cfg)
    with SeedEnvs([fn, fn], processes=True) as envs:
        assert "Handkerchief" in envs.names[1]
        results = check_against_direct(envs, ref, [7, 8], [[5, 17], [None, 2]])
        assert results[0][0][4]["unstable"] is False and results[1][0] is None


def test_make_env_partial_works_in_a_worker():
    """The lead's env_fn, ``functools.partial(dpnlab.envs.make_env, cfg)``: the Config pickles,
    the spawned worker imports dpnlab.envs (torch too: the slowest start here) and matches."""
    from dpnlab.config import compose
    from dpnlab.envs import make_env

    fn = functools.partial(make_env, compose(["task=reacher", "threads=1", "learn.steps=4"]))
    with SeedEnvs([fn], processes=True) as envs:
        results = check_against_direct(envs, fn, [5], [[a] for a in ACTIONS[:4]])
        assert results[-1][0][3] is True  # truncated after T=4 steps: the TimeLimit came along


def _failing_env_fn(fail: str):
    """An env_fn whose env raises (or dies) on action 2; a local class, pickled by value."""

    class Failing(gym.Env):
        observation_space = gym.spaces.Box(0, 1, (2,), np.float32)
        action_space = gym.spaces.Discrete(3)

        def __init__(self):
            if fail == "create":
                raise ValueError("no such env parameter")

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(2, np.float32), {}

        def step(self, action):
            if action == 2:
                if fail == "die":
                    os._exit(3)
                raise ValueError("boom at action 2")
            return np.ones(2, np.float32), 1.0, False, False, {}

    return Failing


def _dead(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_worker_exception_surfaces_and_closes_the_pool():
    envs = SeedEnvs([REACHER, _failing_env_fn("step")], processes=True)
    pids = [p.pid for p in envs._procs]
    envs.reset([0, 1])
    assert envs.step([0, 1])[1][1] == 1.0
    with pytest.raises(EnvWorkerError, match=r"env 1 \(Failing\).*step\(2\).*ValueError: boom at action 2") as err:
        envs.step([0, 2])
    assert isinstance(err.value.__cause__, ValueError)
    assert "Traceback" in str(err.value)
    assert all(map(_dead, pids)), "an error must close the pool"
    with pytest.raises(RuntimeError, match="closed"):
        envs.step([0, 0])
    envs.close()  # idempotent


def test_worker_creation_error_and_death():
    with pytest.raises(EnvWorkerError, match=r"env 0.*creating the env.*no such env parameter"):
        SeedEnvs([_failing_env_fn("create")], processes=True)
    envs = SeedEnvs([_failing_env_fn("die")], processes=True)
    pid = envs._procs[0].pid
    envs.reset([0])
    t = time.monotonic()
    with pytest.raises(EnvWorkerError, match=r"env 0 \(Failing\): its worker process died \(exit code 3\)"):
        envs.step([2])
    assert time.monotonic() - t < 30 and _dead(pid)


def test_close_leaves_no_child():
    import multiprocessing as mp

    envs = SeedEnvs([REACHER, REACHER], processes=True)
    pids = [p.pid for p in envs._procs]
    assert not any(map(_dead, pids))
    envs.reset([0, 1])
    envs.close()
    assert all(map(_dead, pids))
    assert not [c for c in mp.active_children() if c.pid in pids]


def test_workers_die_with_a_killed_parent(tmp_path):
    """SIGKILL of the parent (no cleanup runs): each worker sees its pipe close and exits."""
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent("""
        import functools, os, sys, time
        import gymnasium as gym
        from dpnlab.seeds.envs import SeedEnvs
        if __name__ == "__main__":
            fn = functools.partial(gym.make, "dpnlab_tasks:dpnlab/Reacher-v0", n_dof=2)
            envs = SeedEnvs([fn, fn], processes=True)
            envs.reset([0, 1])
            print(*[p.pid for p in envs._procs], flush=True)
            time.sleep(600)
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(x) for x in proc.stdout.readline().split()]
        assert len(pids) == 2
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not all(map(_gone, pids)):
        time.sleep(0.2)
    assert all(map(_gone, pids)), "workers outlived their parent"


def _gone(pid: int) -> bool:
    """Exited (a zombie waiting for init to reap it counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True
