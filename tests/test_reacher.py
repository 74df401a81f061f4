"""The n-DOF reacher (tasks/reacher.py): kinematics, reward, actions, image, demonstrator."""

import math
import subprocess
import sys
from pathlib import Path

import dpnlab_tasks  # noqa: F401  (registers dpnlab/Reacher-v0)
import gymnasium as gym
import numpy as np
import pytest
from dpnlab_tasks.reacher import (
    ARM_LEVEL,
    DELTAS,
    TARGET_LEVEL,
    TARGET_X,
    TARGET_Y,
    ReacherEnv,
    action_index,
    action_meaning,
    fold_goal,
    forward_kinematics,
    split_action,
)
from gymnasium.utils.env_checker import check_env

ROOT = Path(__file__).resolve().parents[1]


def make(n=5, **kw):
    """An env along +x (the geometry these tests were written for; +y has its own tests)."""
    env = ReacherEnv(n_dof=n, **{"zero_pose": "+x", **kw})
    env.reset(seed=0)
    return env


# ---- constants and kinematics ----------------------------------------------------------------
def test_constants():
    assert DELTAS == (-0.0875, -0.0175, 0.0, 0.0175, 0.0875)
    assert (TARGET_X, TARGET_Y) == (0.6830, 0.0)


@pytest.mark.parametrize(
    "angles, ee",
    [
        ((math.pi / 2, -math.pi / 2), (0.5, 0.5)),  # up 0.5 then right 0.5
        ((0.0, math.pi / 2), (0.5, 0.5)),  # right 0.5 then up 0.5
        ((math.pi, 0.0), (-1.0, 0.0)),  # straight back
        ((math.pi / 2, math.pi / 2, math.pi / 2), (-1 / 3, 0.0)),  # up, left, down by 1/3
        ((0.0, 0.0, 0.0, math.pi), (0.5, 0.0)),  # last link folded back: 3/4 - 1/4
    ],
)
def test_forward_kinematics_known_angles(angles, ee):
    pts = forward_kinematics(np.array(angles))
    assert pts.shape == (len(angles) + 1, 2)
    assert pts[0].tolist() == [0.0, 0.0]
    assert pts[-1] == pytest.approx(ee, abs=1e-12)
    env = ReacherEnv(n_dof=len(angles), zero_pose="+x")
    _, info = env.reset(options={"angles": angles})
    assert info["ee"] == pytest.approx(ee, abs=1e-12)
    want_r = -(abs(ee[0] - 0.683) + abs(ee[1]))
    assert info["distance"] == pytest.approx(-want_r, abs=1e-12)


def test_intermediate_joints_n2():
    pts = forward_kinematics(np.array([math.pi / 2, -math.pi / 2]))
    assert pts.tolist() == [pytest.approx([0, 0]), pytest.approx([0, 0.5]), pytest.approx([0.5, 0.5])]


@pytest.mark.parametrize("n", [1, 5, 50])
@pytest.mark.parametrize("pose, ee, r0", [("+x", (1.0, 0.0), -0.317), ("+y", (0.0, 1.0), -1.683),
                                          ("-x", (-1.0, 0.0), -1.683), ("-y", (0.0, -1.0), -1.683)])
def test_start_state_and_reward(n, pose, ee, r0):
    env = ReacherEnv(n_dof=n, zero_pose=pose)
    obs, info = env.reset(seed=3)
    assert env.angles.tolist() == [0.0] * n
    assert info["ee"] == pytest.approx(ee, abs=1e-12)
    # the no-op action keeps the start: +x: -(|1 - 0.683| + 0) = -0.317; +y: -(0.683 + 1) = -1.683
    obs, r, term, trunc, info = env.step(action_index(0, 2))
    assert r == pytest.approx(r0, abs=1e-12)
    assert (term, trunc) == (False, False)


def test_default_zero_pose_is_plus_y_and_base_turn_pays():
    env = ReacherEnv(n_dof=5)
    assert env.zero_pose == "+y"
    env.reset(seed=0)
    # turning the base joint clockwise by 0.0875 rotates the tip (0, 1) to (sin d, cos d)
    _, r, *_ = env.step(action_index(0, 0))
    d = 0.0875
    assert env.ee == pytest.approx((math.sin(d), math.cos(d)), abs=1e-12)
    assert r == pytest.approx(-(abs(math.sin(d) - 0.683) + math.cos(d)), abs=1e-12)
    assert r > -1.683 + 0.08
    with pytest.raises(ValueError, match="^zero_pose:"):
        ReacherEnv(zero_pose="up")


def test_reward_after_a_move_n2():
    env = ReacherEnv(n_dof=2, zero_pose="+x")
    env.reset(options={"angles": (math.pi / 2, -math.pi / 2 - 0.0875)})
    _, r, *_ = env.step(action_index(1, 4))  # joint 1 by +0.0875 -> (pi/2, -pi/2)
    assert r == pytest.approx(-(abs(0.5 - 0.683) + 0.5), abs=1e-12)  # -0.683


# ---- actions ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "a, joint, k",
    [(0, 0, 0), (2, 0, 2), (4, 0, 4), (5, 1, 0), (13, 2, 3), (24, 4, 4), (249, 49, 4), (127, 25, 2)],
)
def test_action_mapping(a, joint, k):
    assert split_action(a) == (joint, DELTAS[k])
    assert action_index(joint, k) == a
    assert action_meaning(a).startswith(f"joint {joint}:")


def test_action_mapping_roundtrip_and_bounds():
    env = make(7)
    assert env.action_space.n == 35
    for a in range(35):
        j, d = env.split_action(a)
        assert env.action_index(j, DELTAS.index(d)) == a
    assert env.action_meaning(13) == "joint 2: +0.0175 rad"
    assert env.action_meaning(5) == "joint 1: -0.0875 rad"
    for bad in (-1, 35):
        with pytest.raises(ValueError, match="^action:"):
            env.split_action(bad)
        with pytest.raises(ValueError, match="^action:"):
            env.step(bad)
    with pytest.raises(ValueError, match="^joint:"):
        env.action_index(7, 0)
    with pytest.raises(ValueError, match="^k:"):
        action_index(0, 5)


@pytest.mark.parametrize("a", [0, 3, 7, 14, 22, 24])
def test_step_moves_only_the_chosen_joint(a):
    env = make(5)
    rng = np.random.default_rng(a)
    start = rng.uniform(-1, 1, 5)
    env.reset(options={"angles": start})
    env.step(a)
    j, d = a // 5, DELTAS[a % 5]
    want = start.copy()
    want[j] += d
    np.testing.assert_allclose(env.angles, want, atol=1e-15)
    assert np.count_nonzero(env.angles != start) == (0 if d == 0 else 1)


# ---- observation image ---------------------------------------------------------------------
def test_observation_space_and_dtype():
    env = ReacherEnv(n_dof=5)
    assert env.observation_space == gym.spaces.Box(0, 255, (84, 84, 1), np.uint8)
    obs, _ = env.reset()
    assert obs.shape == (84, 84, 1) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    obs2, *_ = env.step(0)
    assert obs2.shape == (84, 84, 1) and obs2.dtype == np.uint8
    assert not np.shares_memory(obs, obs2)  # replay memory may keep references


@pytest.mark.parametrize("n", [1, 5, 50])
def test_image_base_ee_lit_corner_dark(n):
    env = ReacherEnv(n_dof=n, zero_pose="+x")
    rng = np.random.default_rng(n)
    for _ in range(5):
        obs, info = env.reset(options={"angles": rng.uniform(-np.pi, np.pi, n)})
        img = obs[..., 0]
        assert img[env.world_to_pixel((0.0, 0.0))] == ARM_LEVEL
        assert img[env.world_to_pixel(info["ee"])] == ARM_LEVEL
        for corner in [(0, 0), (0, 83), (83, 0), (83, 83)]:
            assert img[corner] == 0
        # a pixel far from everything: upper-left region, off the arm when it points right/down
    env.reset(options={"angles": np.r_[-np.pi / 2, np.zeros(n - 1)]})  # arm straight down
    img = env._obs()[..., 0]
    assert img[env.world_to_pixel((-0.7, 0.7))] == 0
    assert img[env.world_to_pixel((0.0, -1.0))] == ARM_LEVEL
    assert img[env.world_to_pixel((0.0, -0.5))] == ARM_LEVEL


def test_whole_reachable_disc_fits():
    env = ReacherEnv(n_dof=3)
    for phi in np.linspace(0, 2 * np.pi, 16, endpoint=False):
        _, info = env.reset(options={"angles": (phi, 0.0, 0.0)})
        r, c = env.world_to_pixel(info["ee"])
        assert 1 <= r <= 82 and 1 <= c <= 82
        assert env._obs()[r, c, 0] == ARM_LEVEL


def test_target_is_drawn_and_image_tracks_the_arm():
    env = ReacherEnv(n_dof=5)
    obs_up, _ = env.reset(options={"angles": (math.pi / 2, 0, 0, 0, 0)})  # arm up, target free
    assert obs_up[env.world_to_pixel((TARGET_X, TARGET_Y)) + (0,)] == TARGET_LEVEL
    levels = set(np.unique(obs_up).tolist())
    assert levels == {0, TARGET_LEVEL, ARM_LEVEL}
    obs_next, *_ = env.step(action_index(0, 4))
    assert not np.array_equal(obs_up, obs_next)  # the image reflects a move of 0.0875 rad
    obs_again, _ = env.reset(options={"angles": (math.pi / 2, 0, 0, 0, 0)})
    assert np.array_equal(obs_up, obs_again)  # deterministic


def test_rgb_render():
    env = ReacherEnv(n_dof=5, render_mode="rgb_array", render_size=200)
    env.reset()
    img = env.render()
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8
    assert (img[0, 0] == 255).all()  # white background
    assert (img != 255).any(axis=-1).sum() > 100  # the arm is drawn
    assert ReacherEnv(n_dof=5).render() is None


def test_check_env_passes():
    for mode in (None, "rgb_array"):
        env = gym.make("dpnlab/Reacher-v0", n_dof=5, render_mode=mode)
        check_env(env.unwrapped, skip_render_check=False)


def test_registered_and_truncated_by_time_limit():
    env = gym.make("dpnlab/Reacher-v0", n_dof=3, max_episode_steps=4)
    env.reset(seed=0)
    flags = [env.step(2)[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 3 + [(False, True)]
    assert env.action_space.n == 15


@pytest.mark.parametrize(
    "kwargs, prefix",
    [
        ({"n_dof": 0}, "n_dof: must be an integer >= 1, got 0"),
        ({"n_dof": 2.5}, "n_dof:"),
        ({"n_dof": True}, "n_dof:"),
        ({"obs_size": 8}, "obs_size:"),
        ({"line_width": 0}, "line_width:"),
        ({"render_mode": "depth_array"}, "render_mode:"),
        ({"demo_expert_prob": 1.5}, "demo_expert_prob:"),
        ({"success_distance": 0}, "success_distance: must be a finite number > 0, got 0"),
    ],
)
def test_bad_kwargs(kwargs, prefix):
    with pytest.raises(ValueError) as e:
        ReacherEnv(**kwargs)
    assert str(e.value).startswith(prefix)


def test_no_torch_import():
    code = "import sys, tasks.reacher, tasks; assert 'torch' not in sys.modules; assert 'dpnlab' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# ---- demonstrator ----------------------------------------------------------------------------
def test_fold_goal_reaches_target():
    for n in (2, 3, 5, 50):
        for base in (0.0, math.pi / 2):
            ee = forward_kinematics(fold_goal(n, base), base)[-1]
            assert ee == pytest.approx((TARGET_X, TARGET_Y), abs=1e-9)


def _avg_step_reward(policy, n=5, T=30, seeds=range(6), pose="+x"):
    out = []
    for s in seeds:
        env = ReacherEnv(n_dof=n, zero_pose=pose)
        env.reset(seed=s)
        rng = np.random.default_rng(s)
        act = {
            "random": lambda env=env, rng=rng: int(rng.integers(env.action_space.n)),
            "demo": lambda env=env, rng=rng: env.demo_action(rng),
            "greedy": env.greedy_action,
            "expert": env.expert_action,
        }[policy]
        out.append(np.mean([env.step(act())[1] for _ in range(T)]))
    return float(np.mean(out))


@pytest.mark.parametrize("n", [5, 50])
def test_demonstrator_between_random_and_good(n):
    r = {k: _avg_step_reward(k, n=n) for k in ("random", "demo", "greedy", "expert")}
    # greedy one-step lookahead cannot leave the stretched start: exactly -0.317 per step
    assert r["greedy"] == pytest.approx(-0.317, abs=1e-9)
    assert r["random"] + 0.03 < r["demo"] < r["greedy"] < r["expert"] - 0.05, r


@pytest.mark.parametrize("n", [5, 15])
def test_demonstrator_from_plus_y(n):
    """Along +y (the default) a move pays at once: greedy leaves the start, the demonstrator
    sits between random (-1.6) and the expert (-0.65)."""
    r = {k: _avg_step_reward(k, n=n, pose="+y") for k in ("random", "demo", "greedy", "expert")}
    assert r["greedy"] == pytest.approx(-0.607, abs=2e-3)
    assert r["random"] + 0.4 < r["demo"] < r["expert"] - 0.2, r


def test_demo_action_valid_and_seeded():
    env = make(5)
    a1 = [env.demo_action(np.random.default_rng(7)) for _ in range(3)]
    assert len(set(a1)) == 1  # same rng state -> same action
    rng = np.random.default_rng(0)
    acts = [env.demo_action(rng) for _ in range(200)]
    assert all(0 <= a < 25 for a in acts)
    assert ReacherEnv(n_dof=5, demo_expert_prob=1.0, zero_pose="+x").demo_action(rng) == env.expert_action()
