"""Cloth environments: seconds per pick-and-drop, render time per frame, and the wall time
of the paper's handkerchief budget, on one core.

Run: ``python bench/bench_cloth.py [--actions N] [--full]``. Random actions. Rows:

* ``pick-and-drop``: the primitive alone (lift, carry, lower, release, settle), median wall
  time, and its CPU (process) time, which other jobs on the machine disturb less;
* ``sim steps / action``: simulation steps per pick-and-drop, the settle phase's share and
  how often it ended by the velocity criterion (``settle_velocity``) before its limit;
* ``env.step``: the primitive plus the 84x84 render and the reward's segmentation, median;
* ``render 84`` / ``render 336``: one frame (two-sided colouring + MuJoCo offscreen render);
* ``renderer creation``: the first frame at a new size (one ``mujoco.Renderer``);
* ``handkerchief budget``: 16 iterations x 5 episodes x 30 steps = 2400 env steps with
  resets, the environment side of one ``dpnlab train task=handkerchief`` run (no learning).
  Estimated from the mean ``env.step`` time unless ``--full`` runs all 2400 steps.

Target: <= 0.3 s per pick-and-drop; the paper's robot needed ~6 s per sample.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
if hasattr(os, "sched_setaffinity"):  # one core, as a training job would get
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    except OSError:
        pass
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from dpnlab_tasks.cloth.gl import GL_BACKEND
from dpnlab_tasks.cloth.handkerchief import HandkerchiefEnv
from dpnlab_tasks.cloth.tshirt import TShirtEnv

TARGET_S = 0.3
BUDGET = 16 * 5 * 30  # Table 2: I x M x T
EPISODE = 30


class _Timed:
    """Wraps the env's pick-and-drop primitive to time each call; delegates the rest."""

    def __init__(self, inner):
        self.inner = inner
        self.last = 0.0
        self.cpu = 0.0
        self.results = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __call__(self, *args, **kwargs):
        t, c = time.perf_counter(), time.process_time()
        out = self.inner(*args, **kwargs)
        self.last = time.perf_counter() - t
        self.cpu = time.process_time() - c
        self.results.append(out)
        return out


def time_actions(env, n: int, seed: int = 0, results: list | None = None):
    """(primitive wall seconds, env.step wall seconds, unstable count, primitive CPU
    seconds) over ``n`` random actions, resetting every ``EPISODE`` steps like the loop;
    the primitive's results (sim steps, settle steps) are appended to ``results``."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    prim, steps, unstable, cpu = [], [], 0, []
    timed = _Timed(env.primitive)
    env.primitive = timed
    try:
        for i in range(n):
            if i and i % EPISODE == 0:
                env.reset()
            t = time.perf_counter()
            _, _, _, _, info = env.step(int(rng.integers(env.action_space.n)))
            steps.append(time.perf_counter() - t)
            prim.append(timed.last)
            cpu.append(timed.cpu)
            if info["unstable"]:
                unstable += 1
                env.reset()
    finally:
        env.primitive = timed.inner
    if results is not None:
        results.extend(timed.results)
    return prim, steps, unstable, cpu


def time_render(env, size: int, n: int = 30) -> tuple[float, float]:
    env.renderer.close()
    t = time.perf_counter()
    env.renderer.render(env.data, size)
    first = time.perf_counter() - t
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        env.renderer.render(env.data, size)
        ts.append(time.perf_counter() - t)
    return first, float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--actions", type=int, default=20, help="random actions per task")
    ap.add_argument("--full", action="store_true", help="run the whole 2400-step budget")
    args = ap.parse_args()

    print(f"cloth envs, 1 core, MUJOCO_GL={GL_BACKEND or os.environ.get('MUJOCO_GL', '?')},"
          f" {args.actions} random actions per task")
    print(f"{'task':<13} {'measure':<22} {'median':>10} {'p90':>10}  note")
    rows = []
    step_means = {}
    for name, cls in (("handkerchief", HandkerchiefEnv), ("tshirt", TShirtEnv)):
        env = cls()
        res = []
        prim, steps, unstable, cpu = time_actions(env, args.actions, results=res)
        step_means[name] = float(np.mean(steps))
        sim = [r.steps for r in res]
        settle = [r.settle_steps for r in res]
        early = np.mean([r.settled for r in res])
        note = (f"median {np.median(sim):.0f} (p90 {np.percentile(sim, 90):.0f}), of which "
                f"settle {np.median(settle):.0f} of at most "
                f"{env.primitive_params.settle_steps}; settled before the limit: "
                f"{100 * early:.0f}%")
        rows.append((name, "sim steps / action", None, None, note))
        ok = "ok" if np.median(prim) <= TARGET_S else f"over the {TARGET_S} s target"
        rows.append((name, "pick-and-drop", np.median(prim), np.percentile(prim, 90),
                     f"{ok}; unstable: {unstable}"))
        rows.append((name, "pick-and-drop (CPU)", np.median(cpu), np.percentile(cpu, 90),
                     "process time: less sensitive to other load"))
        rows.append((name, "env.step", np.median(steps), np.percentile(steps, 90),
                     "incl. render + reward"))
        for size in (env.obs_size, env.render_size):
            first, med = time_render(env, size)
            rows.append((name, f"render {size}", med, None, ""))
            rows.append((name, f"renderer creation {size}", first, None, "once per env"))
        env.close()
    for r in rows:
        p90 = f"{r[3]:.3f} s" if r[3] is not None else ""
        if r[2] is None:
            val = ""
        else:
            val = f"{r[2]:.3f} s" if r[2] >= 0.01 else f"{r[2] * 1000:.2f} ms"
        print(f"{r[0]:<13} {r[1]:<22} {val:>10} {p90:>10}  {r[4]}")

    if args.full:
        env = HandkerchiefEnv()
        t = time.perf_counter()
        _, steps, unstable, _ = time_actions(env, BUDGET)
        wall = time.perf_counter() - t
        env.close()
        print(f"handkerchief budget: {BUDGET} steps (16 x 5 x 30), random policy: "
              f"{wall:.0f} s = {wall / 60:.1f} min measured (unstable: {unstable})")
    else:
        est = step_means["handkerchief"] * BUDGET
        print(f"handkerchief budget: {BUDGET} steps (16 x 5 x 30), random policy: "
              f"~{est:.0f} s = {est / 60:.1f} min estimated from the mean env.step above "
              "(--full measures it)")
    est_t = step_means["tshirt"] * (3 * 5 * 8 + 80)
    print(f"tshirt budget: 120 steps + 80 demonstration steps: ~{est_t:.0f} s estimated")


if __name__ == "__main__":
    main()
