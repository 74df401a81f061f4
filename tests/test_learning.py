"""Seeded learning tests: DDPN on the image reacher beats the random policy within a small budget.

The runs use :class:`dpnlab.seed_run.Run` in-process (the loop ``dpnlab train`` drives, minus the
MLflow logging of the same per-iteration metric dicts), with Table 1's M=5 episodes of T=30
steps and N=2 target updates per episode, but a smaller budget: I iterations, U=5 epochs,
local memory E=150 and Adam lr 1e-3 (the default 1e-4 with U=80, E=450 needs many minutes).

Two measures, both against ``algo=random`` with the same seed:
* ``train/avg_reward`` of the last iteration (the paper's learning curve);
* the trained softmax policy's mean step reward over 10 fresh episodes, against the random
  policy's over 50 episodes with the same reset seeds (less noisy than one iteration).

The tests run on the default start pose (``task.zero_pose=+y``: the tip starts at (0, 1),
1.683 from the target; random acting scores about -1.6 per step and turning the base joint
pays at once), where the margins over random are far larger than MARGIN. The figures below
were measured along +x (the stretched start at -0.317, random about -0.41), the harder
reading on which the tests were first calibrated; they passed there too.

Measured on the 2-core dev machine along +x (policy over 10 episodes vs random over 50, per step):

task.n_dof=2, I=3 (quick test, ~35-55 s):
  seed 0: train [-0.431, -0.381, -0.377], policy -0.347 vs random -0.451
  seed 1: train [-0.421, -0.387, -0.365], policy -0.355 vs random -0.416
  seed 2: train [-0.411, -0.381, -0.355], policy -0.341 vs random -0.418
  seed 3: train [-0.437, -0.380, -0.350], policy -0.347 vs random -0.431
  seed 4: train [-0.398, -0.466, -0.371], policy -0.384 vs random -0.428
  (with I=2 seed 2 did not separate: policy -0.430 vs random -0.418)
task.n_dof=5, I=4 (slow test, ~50-110 s per seed):
  seed 0: train [-0.453, -0.397, -0.358, -0.348], policy -0.344 vs random -0.409
  seed 1: train [-0.401, -0.407, -0.353, -0.345], policy -0.350 vs random -0.420
  seed 2: train [-0.450, -0.399, -0.429, -0.348], policy -0.352 vs random -0.409
  seed 3: train [-0.401, -0.399, -0.351, -0.342], policy -0.350 vs random -0.407
  seed 4: train [-0.419, -0.404, -0.357, -0.349], policy -0.347 vs random -0.401
  random's own train/avg_reward over 4 iterations (n_dof=5): mean -0.418, -0.408, -0.406 (seeds 0-2)
"""

from __future__ import annotations

import numpy as np
import pytest

from dpnlab.config import validate
from dpnlab.envs import episode_seed
from dpnlab.seed_run import Run

SMALL_BUDGET = ["learn.memory=150", "learn.epochs=5", "learn.lr=1e-3"]
MARGIN = 0.02          # per-step reward; measured margins are 0.04-0.10
EVAL_STREAM = 3        # episode-seed stream not used by training (0), eval (1) or rollout strips (2)


def make_cfg(*overrides: str):
    from hydra import compose, initialize_config_module
    with initialize_config_module("dpnlab_conf", version_base=None):
        return validate(compose("config", overrides=["task=reacher", "device=cpu", "threads=1", *overrides]))


def _timers() -> dict:
    return {"env": 0.0, "update": 0.0, "losses": [], "unstable": 0}


def policy_reward(run: Run, episodes: int, seed: int) -> float:
    """Mean per-step reward of the run's acting policy (no learning) over fresh episodes."""
    return float(np.mean([run.run_episode(episode_seed(seed, EVAL_STREAM, k), False, False, _timers())
                          for k in range(episodes)]))


def learn_and_compare(seed: int, *overrides: str) -> dict:
    cfg = make_cfg("algo=ddpn", f"seed={seed}", *SMALL_BUDGET, *overrides)
    run = Run(cfg, root=None)
    run.initialise()
    history = [run.iteration() for _ in range(cfg.iterations)]
    rand_cfg = make_cfg("algo=random", f"seed={seed}", *SMALL_BUDGET, *overrides)
    rand = Run(rand_cfg, root=None)
    rand_history = [rand.iteration() for _ in range(rand_cfg.iterations)]
    return {"train": [h["train/avg_reward"] for h in history],
            "random_train": [h["train/avg_reward"] for h in rand_history],
            "policy": policy_reward(run, 10, seed),
            "random_policy": policy_reward(rand, 50, seed),
            "samples": run.state.samples}


def _assert_beats_random(res: dict, iterations: int) -> None:
    assert res["samples"] == iterations * 5 * 30
    random_mean = float(np.mean(res["random_train"]))
    msg = str(res)
    assert res["train"][-1] > random_mean + MARGIN, msg                # learning curve ends above random
    assert res["policy"] > res["random_policy"] + MARGIN, msg          # the learned policy beats random
    assert res["train"][-1] > res["train"][0], msg                     # and it improved on itself


def test_ddpn_2dof_beats_random_quickly():
    res = learn_and_compare(0, "task.n_dof=2", "iterations=3")
    _assert_beats_random(res, 3)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ddpn_5dof_beats_random(seed):
    res = learn_and_compare(seed, "task.n_dof=5", "iterations=4")
    _assert_beats_random(res, 4)
