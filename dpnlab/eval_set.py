"""The task's fixed evaluation set: one set of transitions, the same for every algorithm.

Why: Eq. 18 measured on each learner's own local memory D compares numbers on different
data (each D holds that learner's recent behaviour, and the floor of the error depends on how
often it takes bad actions). Fig. 7's comparison needs common ground, so every value-based
learner also measures Eq. 18 on this set at each target update (:mod:`dpnlab.diagnostics`).

The set is ``learn.eval_set`` transitions (default: E, the local memory's size) of a
uniform-random policy in episodes of T steps, recorded with a fixed seed (:data:`SEED`, not
the run's) and cached beside the demonstrations, keyed by everything that makes it (task,
size, T, the env's code: :func:`dpnlab.demos.cache_path`). Recorded once per task setting and
machine; every later run, algorithm and seed loads the same file.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from dpnlab import demos
from dpnlab.memory import Batch

SEED = 20190101   # the set's own seed: the same transitions for every run of a task setting
FOLDER = "eval_sets"


def uniform_chooser(env: gym.Env, rng: np.random.Generator) -> int:
    """A uniform-random action: the set favours no learner's behaviour policy."""
    return int(rng.integers(env.action_space.n))


def evaluation_set(env: gym.Env, env_id: str, task_kwargs: dict, n: int, steps: int, root: Path | None) -> Batch:
    """The cached set of ``n`` transitions for this task setting, recorded on first use
    (``root`` None: recorded and not cached; the same transitions, the seed is the set's own)."""
    if root is None:
        return demos.record(env, n, steps, SEED, chooser=uniform_chooser)
    meta = demos.env_meta(env, env_id, task_kwargs)
    path = demos.cache_path(root, meta, n, steps, SEED, {**demos.generator_key(env), "policy": "uniform"}, FOLDER)
    if path.is_file():
        return demos.load(path, meta)
    batch = demos.record(env, n, steps, SEED, chooser=uniform_chooser)
    demos.save(path, batch, meta)
    return batch
