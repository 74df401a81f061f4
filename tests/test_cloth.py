"""The MuJoCo cloth environments: rewards that respond to folds, two-sided colouring,
action mapping, determinism, gymnasium's env checker, robustness and parameter checks.

Each pick-and-drop takes ~0.1-0.4 s on one core, so the scripted sequences here are short.
"""

import logging

import dpnlab_tasks  # noqa: F401  (registers the ids)
import gymnasium as gym
import mujoco
import numpy as np
import pytest
from dpnlab_tasks.cloth.handkerchief import HandkerchiefEnv
from dpnlab_tasks.cloth.tshirt import TShirtEnv


@pytest.fixture(scope="module")
def hk():
    env = HandkerchiefEnv(render_mode="rgb_array")
    yield env
    env.close()


@pytest.fixture(scope="module")
def shirt():
    env = TShirtEnv(render_mode="rgb_array")
    yield env
    env.close()


def flip_flat(env):
    """Mirror the flat cloth in place (y -> -y): every triangle now faces away from the
    camera, red side up. A rendering check only; this pose is not reached physically."""
    d = env.data
    for i, adr in enumerate(env._vert_qadr):
        y0 = env._body_pos0[i, 1]
        d.qpos[adr + 1] = -2 * y0  # y -> -y
    mujoco.mj_forward(env.model, d)
    env._observe()


# ----------------------------------------------------------------------------- handkerchief
def test_flat_start_is_green(hk):
    obs, info = hk.reset(seed=0)
    assert obs.shape == (84, 84, 3) and obs.dtype == np.uint8
    assert info["unstable"] is False
    assert info["red_fraction"] < 0.002
    # a 0.3 m cloth under a 0.7 m view: (0.3/0.7)^2 = 0.184 of the image
    assert info["green_fraction"] == pytest.approx((0.3 / 0.7) ** 2, abs=0.02)


def corner_to_corner(env):
    """Scripted fold: grasp the top-left corner vertex, drop it on the bottom-right corner."""
    p = env.data.flexvert_xpos
    tl = int(np.argmin(p[:, 0] - p[:, 1]))
    br = int(np.argmax(p[:, 0] - p[:, 1]))
    res = env.primitive(env.data, p[tl, :2].copy(), p[br, :2].copy())
    assert res.grasped_vertex == tl and not res.unstable
    # no tunnelling: the dropped corner rests on the other layer, not on the table
    # beneath it (a layer is 2 x radius = 8 mm thick)
    assert env.data.flexvert_xpos[tl, 2] > env.data.flexvert_xpos[br, 2] + 0.004
    env._observe()
    return env._reward_terms(env._labels)


def test_corner_to_corner_fold_shows_both_colours(hk):
    _, info0 = hk.reset(seed=0)
    r, terms = corner_to_corner(hk)
    # ideally half the cloth turns over: 0.184 / 2 = 0.092; the crease keeps it a bit short
    assert r > 0.05 and r > info0["red_fraction"] + 0.05
    assert terms["green_fraction"] > 0.005  # both colours present


def test_flip_sequence_raises_red(hk):
    hk.reset(seed=0)
    rewards = []
    # top-left corner to the bottom-middle table point, then turn the rest over towards
    # the bottom-right
    for p, d in [(0, 4), (4, 5)]:
        _, r, term, trunc, info = hk.step(hk.action_index(p, d))
        assert not term and not trunc and not info["unstable"]
        assert r == info["red_fraction"]
        rewards.append(r)
    assert rewards[0] > 0.04
    assert rewards[1] > rewards[0] + 0.01


def test_facing_is_per_triangle_and_flips_with_the_cloth(hk):
    hk.reset(seed=0)
    assert hk.renderer.facing_camera(hk.data).all()
    flip_flat(hk)
    assert not hk.renderer.facing_camera(hk.data).any()
    labels = hk.labels()
    red = np.count_nonzero(labels == hk.label_names.index("red")) / labels.size
    green = np.count_nonzero(labels == hk.label_names.index("green")) / labels.size
    assert red == pytest.approx((0.3 / 0.7) ** 2, abs=0.02) and green < 0.002


def _fold_corner(env, inward=0.1):
    """Scripted corner fold: the top-left corner vertex onto a point ``inward`` metres in
    along x and y (towards the cloth). Returns the label images before and after."""
    before = env.labels().copy()
    p = env.data.flexvert_xpos
    tl = int(np.argmin(p[:, 0] - p[:, 1]))
    res = env.primitive(env.data, p[tl, :2].copy(), p[tl, :2] + np.array([inward, -inward]))
    assert not res.unstable
    env._observe()
    return before, env.labels()


def test_folded_corner_shows_red_over_green(hk):
    hk.reset(seed=0)
    before, after = _fold_corner(hk)
    red, green = hk.label_names.index("red"), hk.label_names.index("green")
    flap = after == red
    assert flap.sum() > 30  # the flap shows its red face ...
    assert (before[flap] == green).mean() > 0.8  # ... on top of where green cloth was
    assert (after == green).sum() > 300  # the rest is still green


def test_folded_corner_shows_green_over_red(hk):
    hk.reset(seed=0)
    # turn the cloth over: bottom-right corner to the far top-left table point
    _, _, _, _, info = hk.step(hk.action_index(5, 0))
    assert info["red_fraction"] > 0.08 and info["green_fraction"] < 0.002
    before, after = _fold_corner(hk, inward=0.08)
    red, green = hk.label_names.index("red"), hk.label_names.index("green")
    flap = after == green
    assert flap.sum() > 20  # the folded corner of the red-up cloth shows green ...
    assert (before[flap] == red).mean() > 0.8  # ... on top of where red cloth was
    assert (after == red).sum() > 300


def test_image_and_state_rewards_agree(hk):
    hk.reset(seed=0)
    hk.step(hk.action_index(0, 4))
    img_labels = hk.labels(hk._obs)
    state_labels = hk.state_labels(84)
    red = hk.label_names.index("red")
    a = np.count_nonzero(img_labels == red) / img_labels.size
    b = np.count_nonzero(state_labels == red) / state_labels.size
    assert a > 0.03 and b == pytest.approx(a, rel=0.2, abs=0.01)


def test_state_reward_source():
    env = HandkerchiefEnv(reward_source="state")
    _, info = env.reset(seed=0)
    assert info["red_fraction"] < 0.002 and info["green_fraction"] > 0.15
    _, r, _, _, info = env.step(env.action_index(0, 4))
    assert r > 0.04 and info["green_fraction"] > 0.005
    env.close()


def test_handkerchief_action_mapping(hk):
    hk.reset(seed=0)
    assert hk.action_space.n == 36
    seen = set()
    for p in range(6):
        for d in range(6):
            a = hk.action_index(p, d)
            assert a == p * 6 + d and hk.split_action(a) == (p, d)
            seen.add(a)
    assert seen == set(range(36))
    with pytest.raises(ValueError):
        hk.split_action(36)
    with pytest.raises(ValueError):
        hk.action_index(6, 0)
    picks = hk.pick_points()
    # flat start: the cloth spans u, v in 0.5 -+ 0.214; inset 10% of the box
    assert picks.shape == (6, 2)
    assert picks[0] == pytest.approx((0.5 - 0.214 + 0.043, 0.5 - 0.214 + 0.043), abs=0.01)
    assert picks[5] == pytest.approx((0.5 + 0.214 - 0.043, 0.5 + 0.214 - 0.043), abs=0.01)
    drops = hk.drop_points()
    # drop_extent 0.25: u in 0.25, 0.5, 0.75; v in 0.25, 0.75
    assert drops[0] == pytest.approx((0.25, 0.25)) and drops[5] == pytest.approx((0.75, 0.75))
    assert "top left" in hk.action_meaning(hk.action_index(0, 5))
    assert "bottom right" in hk.action_meaning(hk.action_index(0, 5))


def test_render_and_grid(hk):
    hk.reset(seed=0)
    frame = hk.render()
    assert frame.shape == (336, 336, 3) and frame.dtype == np.uint8
    grid = hk.render_grid()
    assert grid.shape == frame.shape and grid.dtype == np.uint8
    assert np.abs(grid.astype(int) - frame).sum() > 0  # numbers drawn
    # a pick label is drawn at pick point 0: white circle there
    u, v = hk.pick_points()[0]
    assert grid[int(v * 336), int(u * 336)].min() > 200 or grid[int(v * 336) - 3:int(v * 336) + 3,
                                                                int(u * 336) - 3:int(u * 336) + 3].max() > 240


# ----------------------------------------------------------------------------- t-shirt
def test_tshirt_start_markers_and_reward(shirt):
    _obs, info = shirt.reset(seed=0)
    mk = shirt.markers()
    assert all(m.visible for m in mk.values())
    # hem corners start at Algorithm 3's InitHem
    assert mk["hem_r"].position == pytest.approx((0.675, 0.8), abs=0.04)
    assert mk["hem_l"].position == pytest.approx((0.325, 0.8), abs=0.04)
    assert mk["sleeve_r"].position[0] > 0.8 and mk["sleeve_l"].position[0] < 0.2
    assert info["shirt_reward"] < -1.2


def test_tshirt_sleeve_fold_raises_reward(shirt):
    _, info0 = shirt.reset(seed=0)
    picks = shirt.pick_points()
    mk = shirt.markers()
    p = int(np.argmin(((picks - np.asarray(mk["sleeve_l"].position)) ** 2).sum(-1)))
    _, r, _, trunc, _info = shirt.step(shirt.action_index(p, 12))  # drop at (0.5, 0.6)
    assert not trunc
    assert r > info0["shirt_reward"] + 0.3


def test_tshirt_action_mapping(shirt):
    shirt.reset(seed=0)
    assert shirt.action_space.n == 200
    for a in (0, 19, 20, 137, 199):
        p, d = shirt.split_action(a)
        assert a == p * 20 + d == shirt.action_index(p, d)
    assert shirt.pick_points().shape == (10, 2)
    drops = shirt.drop_points()
    assert drops.shape == (20, 2)
    assert drops[1] == pytest.approx((0.325, 0.208)) and drops[3] == pytest.approx((0.675, 0.208))


# ----------------------------------------------------------------------------- shared
@pytest.mark.parametrize("env_id", ["dpnlab/Handkerchief-v0", "dpnlab/TShirt-v0"])
def test_same_seed_same_observations(env_id):
    def rollout(seed):
        env = gym.make(env_id, max_episode_steps=5, perturbation=0.5)
        obs, _ = env.reset(seed=seed)
        frames = [obs]
        for a in (3, 17):
            frames.append(env.step(a)[0])
        env.close()
        return frames

    a, b = rollout(3), rollout(3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = rollout(4)
    assert not np.array_equal(a[0], c[0])  # the perturbation depends on the seed


@pytest.mark.parametrize("cls", [HandkerchiefEnv, TShirtEnv])
def test_env_checker(cls):
    from gymnasium.utils.env_checker import check_env

    env = cls()
    check_env(env, skip_render_check=True)
    env.close()


def test_made_env_and_time_limit():
    env = gym.make("dpnlab/Handkerchief-v0", max_episode_steps=2)
    env.reset(seed=0)
    assert env.step(0)[3] is False
    _, _, term, trunc, _ = env.step(0)
    assert term is False and trunc is True
    env.close()


def _nan_state(env):
    env.data.qvel[5] = np.nan


def _explode(env):
    env.data.qpos[env._vert_qadr[7] + 2] = 50.0  # one vertex 50 m up


@pytest.mark.parametrize(
    "kwargs,corrupt",
    [({"timestep": 0.5}, None), ({}, _nan_state), ({}, _explode)],
    ids=["absurd-timestep", "nan", "exploding-vertex"],
)
def test_unstable_simulation_truncates_cleanly(kwargs, corrupt, caplog, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to ./MUJOCO_LOG.TXT
    env = HandkerchiefEnv(**kwargs)
    _obs0, _ = env.reset(seed=0)
    if corrupt is not None:
        corrupt(env)
    with caplog.at_level(logging.WARNING, logger="dpnlab_tasks.cloth.base"):
        truncs = []
        for a in (5, 30, 12):
            obs, r, term, trunc, info = env.step(a)
            truncs.append(trunc)
            assert term is False
            assert obs.shape == (84, 84, 3) and np.isfinite(r)
            if trunc:
                break
    assert truncs[-1] is True and info["unstable"] is True and info["unstable_reason"]
    # the outcome of the last stable observation (the one returned) is kept
    assert type(info["is_success"]) is bool and 0.0 <= info["flipped"] <= 1.0
    assert any("unstable" in rec.getMessage() for rec in caplog.records)
    # stepping on after the truncation does not crash either
    assert env.step(0)[3] is True
    # and a reset recovers
    _, info = env.reset(seed=0)
    assert info["unstable"] is False
    assert np.isfinite(env.data.qpos).all()
    env.close()


@pytest.mark.parametrize(
    "cls,kwargs,name",
    [
        (HandkerchiefEnv, {"reward_source": "pixels"}, "reward_source"),
        (HandkerchiefEnv, {"perturbation": -0.1}, "perturbation"),
        (HandkerchiefEnv, {"vertex_count": 2}, "vertex_count"),
        (HandkerchiefEnv, {"cloth_size": "big"}, "cloth_size"),
        (HandkerchiefEnv, {"stiffness": 0.0}, "stiffness"),
        (HandkerchiefEnv, {"friction": -1.0}, "friction"),
        (HandkerchiefEnv, {"obs_size": 8}, "obs_size"),
        (HandkerchiefEnv, {"render_mode": "human"}, "render_mode"),
        (HandkerchiefEnv, {"success_flipped": 0.0}, "success_flipped"),
        (TShirtEnv, {"marker_faces": "inside"}, "marker_faces"),
        (TShirtEnv, {"marker_min_pixels": 0}, "marker_min_pixels"),
        (TShirtEnv, {"mass": 0.0}, "mass"),
    ],
)
def test_bad_parameters_name_the_kwarg(cls, kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name}: "):
        cls(**kwargs)


def test_demo_actions_are_valid(hk, shirt):
    rng = np.random.default_rng(0)
    for env in (hk, shirt):
        env.reset(seed=0)
        for _ in range(20):
            a = env.demo_action(rng)
            assert isinstance(a, int) and 0 <= a < env.action_space.n


@pytest.mark.slow
def test_handkerchief_demonstrator_beats_random():
    def mean_reward(policy, seed):
        env = HandkerchiefEnv()
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        total = 0.0
        for _ in range(10):
            a = env.demo_action(rng) if policy == "demo" else int(rng.integers(36))
            total += env.step(a)[1]
        env.close()
        return total / 10

    demo = np.mean([mean_reward("demo", s) for s in range(3)])
    rand = np.mean([mean_reward("random", s) for s in range(3)])
    assert demo > rand


@pytest.mark.slow
def test_tshirt_demonstrator_folds_the_sleeves_in():
    # without its noise, the first steps of the demonstrator bring the sleeves towards the
    # hem centre: the sleeve term rises well above its flat-start value
    gains = []
    for seed in range(3):
        env = TShirtEnv(demo_noise=0.0)
        _, info = env.reset(seed=seed)
        start = info["sleeve_term"]
        rng = np.random.default_rng(seed)
        best = start
        for _ in range(3):
            _, _, _, trunc, info = env.step(env.demo_action(rng))
            assert not trunc
            best = max(best, info["sleeve_term"])
        gains.append(best - start)
        env.close()
    assert np.mean(gains) > 0.5


def _shirt_mean_reward(policy, seed, steps=8):
    """Mean step reward of one t-shirt episode (T = 8 as in Table 3) under ``policy``."""
    env = TShirtEnv()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    total = 0.0
    for _ in range(steps):
        if policy == "random":
            a = int(rng.integers(env.action_space.n))
        elif policy == "demo":
            a = env.demo_action(rng)
        else:
            a = env.expert_action()
        total += env.step(a)[1]
    env.close()
    return total / steps


def test_tshirt_expert_folds_sleeves_then_hem(shirt):
    # the expert's first three actions: both sleeve ends onto the body, then the hem's middle
    # up over them; the finished fold keeps its hem reward although the sleeves are covered
    _, info0 = shirt.reset(seed=0)
    infos = []
    for _ in range(3):
        _, _, _, trunc, info = shirt.step(shirt.expert_action())
        assert not trunc
        infos.append(info)
    assert infos[1]["sleeve_term"] > info0["sleeve_term"] + 0.7  # sleeves in
    assert infos[1]["hem_term"] == pytest.approx(0.0, abs=0.05)  # hem not yet moved
    assert infos[2]["hem_term"] > 0.7  # hem folded up
    assert not (infos[2]["sleeve_r_visible"] and infos[2]["sleeve_l_visible"])
    assert infos[2]["shirt_reward"] > 0.3


@pytest.mark.slow
def test_tshirt_random_below_demo_below_expert():
    # measured (seeds 0-7): random -0.42, demo -0.20, expert +0.26 per step; seeds 0-3 here
    seeds = range(4)
    rand = np.mean([_shirt_mean_reward("random", s) for s in seeds])
    demo = np.mean([_shirt_mean_reward("demo", s) for s in seeds])
    expert = _shirt_mean_reward("expert", 0)  # deterministic from the (unperturbed) start
    assert rand + 0.15 < demo < expert - 0.15
