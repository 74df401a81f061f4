"""The outcomes the paper reports, as the envs put them in ``info``.

Reacher ``distance``/``is_success`` at hand-set joint angles; handkerchief ``flipped`` on
hand-made images (exact pixel counts); t-shirt ``fold_stage`` 0-3 on hand-made markers and
images; then a few checks on the simulated cloth (flat start, a mirrored cloth, the expert's
fold). Expected values are worked out by hand in the comments.
"""

import math

import dpnlab_tasks  # noqa: F401  (registers the ids)
import gymnasium as gym
import mujoco
import numpy as np
import pytest
from dpnlab_tasks.cloth.handkerchief import HandkerchiefEnv, flipped_share
from dpnlab_tasks.cloth.markers import Marker, palette_rgb
from dpnlab_tasks.cloth.tshirt import HEM_UP_TERM, SLEEVE_IN_DISTANCE, TShirtEnv, fold_progress
from dpnlab_tasks.reacher import ReacherEnv, fold_goal

H = 84


# ----------------------------------------------------------------------------- reacher
def test_reacher_distance_and_success_at_hand_set_angles():
    env = ReacherEnv(n_dof=2, zero_pose="+x")
    assert env.success_distance == 0.1
    # stretched along +x: tip (1, 0), |1 - 0.683| + 0 = 0.317
    _, info = env.reset(options={"angles": [0.0, 0.0]})
    assert info["distance"] == pytest.approx(0.317) and info["is_success"] is False
    # (0, pi/2): elbow (0.5, 0), tip (0.5, 0.5): 0.183 + 0.5 = 0.683
    _, info = env.reset(options={"angles": [0.0, math.pi / 2]})
    assert info["distance"] == pytest.approx(0.683) and info["is_success"] is False
    # the two-link fold that puts the tip on the target: distance 0
    _, info = env.reset(options={"angles": fold_goal(2)})
    assert info["distance"] == pytest.approx(0.0, abs=1e-12) and info["is_success"] is True
    # one base step (+0.0875 rad) from there swings the tip about the base on radius 0.683:
    # 0.683 (1 - cos 0.0875) + 0.683 sin 0.0875 = 0.00261 + 0.05969 = 0.0623
    _, r, _, _, info = env.step(env.action_index(0, 4))
    expected = 0.683 * (1 - math.cos(0.0875)) + 0.683 * math.sin(0.0875)
    assert info["distance"] == pytest.approx(expected) == pytest.approx(-r)
    assert info["is_success"] is True  # 0.062 <= 0.1
    tight = ReacherEnv(n_dof=2, zero_pose="+x", success_distance=0.05)
    tight.reset(options={"angles": fold_goal(2)})
    assert tight.step(tight.action_index(0, 4))[4]["is_success"] is False  # 0.062 > 0.05
    # a looser tolerance, 0.32 >= 0.317: the stretched +x start then counts
    loose = ReacherEnv(n_dof=2, zero_pose="+x", success_distance=0.32)
    assert loose.reset()[1]["is_success"] is True


def test_reacher_default_start_is_no_success():
    env = ReacherEnv()  # 5 DOF, +y: tip (0, 1), 0.683 + 1 = 1.683
    _, info = env.reset(seed=0)
    assert info["distance"] == pytest.approx(1.683) and info["is_success"] is False


@pytest.mark.parametrize("bad", [0, -0.1, float("nan"), float("inf"), "0.1", True, None])
def test_reacher_bad_success_distance(bad):
    with pytest.raises(ValueError) as e:
        ReacherEnv(success_distance=bad)
    assert str(e.value).startswith("success_distance: must be a finite number > 0, got ")
    assert "\n" not in str(e.value)


def test_reacher_success_distance_through_gym_make():
    env = gym.make("dpnlab/Reacher-v0", n_dof=3, success_distance=2.0, max_episode_steps=2)
    _, info = env.reset(seed=0)
    assert info["is_success"] is True  # 1.683 <= 2
    assert env.step(2)[4]["is_success"] is True
    env.close()


# ----------------------------------------------------------------------------- handkerchief
NAMES_HK = HandkerchiefEnv.label_names  # table, green, red


def canvas():
    img = np.empty((H, H, 3), np.uint8)
    img[:] = palette_rgb("table")
    return img


def paint(img, name, r0, r1, c0, c1):
    img[r0:r1, c0:c1] = palette_rgb(name)


def test_flipped_share_of_handmade_label_images():
    red, green = NAMES_HK.index("red"), NAMES_HK.index("green")
    start = np.zeros((H, H), np.int16)
    start[20:40, 20:50] = green  # 20 x 30 = 600 cloth pixels
    cloth0 = int(np.count_nonzero(np.isin(start, (green, red))))
    assert cloth0 == 600
    assert flipped_share(start, red, cloth0) == 0.0
    later = start.copy()
    later[20:34, 20:50] = red  # 14 x 30 = 420 red: 420 / 600 = 0.7
    assert flipped_share(later, red, cloth0) == pytest.approx(0.7)
    # a half fold: the top half (300 px) turned over onto the bottom half: 300 red pixels
    # on a cloth now showing 300 px: 300 / 600 = 0.5 (the covered half is gone from view)
    half = np.zeros((H, H), np.int16)
    half[30:40, 20:50] = red
    assert flipped_share(half, red, cloth0) == pytest.approx(0.5)
    assert flipped_share(later, red, 0) == 0.0  # no cloth at the start: 0, not a crash


@pytest.fixture(scope="module")
def hk():
    env = HandkerchiefEnv()
    yield env
    env.close()


def test_handkerchief_flipped_through_the_env_on_handmade_images(hk):
    # the env's own segmentation of painted RGB images, the cloth area kept from the start
    start = canvas()
    paint(start, "green", 20, 40, 20, 50)  # 600 px
    hk._start_episode(hk.labels(start))
    assert hk.cloth_pixels0 == 600
    img = canvas()
    paint(img, "green", 20, 40, 20, 50)
    paint(img, "red", 20, 36, 20, 50)  # 16 x 30 = 480 red: 0.8 exactly, the default bar
    r, terms = hk._reward_terms(hk.labels(img))
    assert terms["flipped"] == pytest.approx(0.8) and terms["is_success"] is True
    assert r == pytest.approx(480 / H**2) == terms["red_fraction"]  # the reward is unchanged
    paint(img, "green", 35, 36, 20, 50)  # one row back to green: 450 / 600 = 0.75
    terms = hk._reward_terms(hk.labels(img))[1]
    assert terms["flipped"] == pytest.approx(0.75) and terms["is_success"] is False
    # red beyond the start's area (a face lifted nearer the camera) is not clipped
    paint(img, "red", 10, 40, 20, 50)  # 900 px
    assert hk._reward_terms(hk.labels(img))[1]["flipped"] == pytest.approx(1.5)


def test_handkerchief_success_flipped_parameter():
    strict = HandkerchiefEnv(success_flipped=0.9)
    start, img = canvas(), canvas()
    paint(start, "green", 20, 40, 20, 50)
    strict._start_episode(strict.labels(start))
    paint(img, "red", 20, 37, 20, 50)  # 510 / 600 = 0.85 < 0.9
    terms = strict._reward_terms(strict.labels(img))[1]
    assert terms["flipped"] == pytest.approx(0.85) and terms["is_success"] is False
    strict.close()


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.01, "0.8", True, float("nan")])
def test_handkerchief_bad_success_flipped(bad):
    with pytest.raises(ValueError, match=r"^success_flipped: "):
        HandkerchiefEnv(success_flipped=bad)


def test_handkerchief_flat_start_and_mirrored_cloth(hk):
    _, info = hk.reset(seed=0)
    # (0.3 / 0.7)^2 x 84^2 = 1296 px of green cloth, no red
    assert hk.cloth_pixels0 == pytest.approx(1296, abs=40)
    assert info["flipped"] == 0.0 and info["is_success"] is False
    # the flat cloth mirrored in place (y -> -y): every triangle red side up, same area
    d = hk.data
    for i, adr in enumerate(hk._vert_qadr):
        d.qpos[adr + 1] = -2 * hk._body_pos0[i, 1]
    mujoco.mj_forward(hk.model, d)
    hk._observe()
    terms = hk._reward_terms(hk._labels)[1]
    assert terms["flipped"] == pytest.approx(1.0, abs=0.03) and terms["is_success"] is True


# ----------------------------------------------------------------------------- t-shirt
def mk(**spec):
    """spec: marker -> (u, v), or absent (hidden)."""
    return {k: Marker(position=spec.get(k, (math.nan, math.nan)), pixels=10 if k in spec else 0,
                      visible=k in spec)
            for k in ("sleeve_r", "sleeve_l", "hem_r", "hem_l")}


HEM0 = {"hem_r": (0.675, 0.8), "hem_l": (0.325, 0.8)}  # InitHem: centre (0.5, 0.8)


def test_fold_progress_stages_on_handmade_markers():
    assert SLEEVE_IN_DISTANCE == 0.4 and HEM_UP_TERM == pytest.approx(0.592)
    # flat: sleeve ends (0.9, 0.3), (0.1, 0.3): 0.4 + 0.5 = 0.9 from c = (0.5, 0.8)
    flat = fold_progress(mk(sleeve_r=(0.9, 0.3), sleeve_l=(0.1, 0.3), **HEM0))
    assert flat == {"sleeves_in": 0, "hem_up": False, "fold_stage": 0, "is_success": False}
    # left sleeve end on the body at (0.45, 0.6): 0.05 + 0.2 = 0.25 <= 0.4
    one = fold_progress(mk(sleeve_r=(0.9, 0.3), sleeve_l=(0.45, 0.6), **HEM0))
    assert one["fold_stage"] == 1 and one["sleeves_in"] == 1
    # right one in too, (0.69, 0.6): 0.19 + 0.2 = 0.39 <= 0.4
    two = fold_progress(mk(sleeve_r=(0.69, 0.6), sleeve_l=(0.45, 0.6), **HEM0))
    assert two["fold_stage"] == 2 and two["hem_up"] is False
    # just beyond it, (0.71, 0.6): 0.41 > 0.4, out
    assert fold_progress(mk(sleeve_r=(0.71, 0.6), sleeve_l=(0.45, 0.6), **HEM0))["fold_stage"] == 1
    # a hidden sleeve marker is folded in and covered (the reward's reading)
    assert fold_progress(mk(sleeve_r=(0.7, 0.6), **HEM0))["fold_stage"] == 2
    # the finished fold: sleeves covered, hem corners at (0.65, 0.25), (0.35, 0.22):
    # hem term 1.08 (test_cloth_markers) >= 0.592
    done = fold_progress(mk(hem_r=(0.65, 0.25), hem_l=(0.35, 0.22)))
    assert done == {"sleeves_in": 2, "hem_up": True, "fold_stage": 3, "is_success": True}


def test_fold_progress_hem_rules_and_order():
    # hem a little over halfway up: corners at v = 0.5, |hem - target| = 0.292 each ->
    # term 2 x 0.3 = 0.6 >= 0.592, up
    half = fold_progress(mk(hem_r=(0.675, 0.5), hem_l=(0.325, 0.5)))
    assert half["hem_up"] is True and half["fold_stage"] == 3
    # a bit less than halfway (v = 0.52): term 2 x (0.592 - 0.312) = 0.56 < 0.592
    assert fold_progress(mk(hem_r=(0.675, 0.52), hem_l=(0.325, 0.52)))["hem_up"] is False
    # one hem corner hidden: not up, even at its target (term 0.592 from one corner)
    one_hem = fold_progress(mk(hem_l=(0.325, 0.208)))
    assert one_hem["hem_up"] is False and one_hem["fold_stage"] == 2
    # no hem marker seen (the reward's "hem folded over", sleeve term 1): not up either;
    # the sleeves are then measured from the hem's start centre (0.5, 0.8)
    hidden = fold_progress(mk(sleeve_r=(0.9, 0.3)))
    assert hidden == {"sleeves_in": 1, "hem_up": False, "fold_stage": 1, "is_success": False}
    assert fold_progress(mk())["fold_stage"] == 2
    # in order: the hem folded up while a sleeve still sticks out counts 1 (first sleeve
    # in), not 2; sleeves_in and hem_up keep the rest. c = (0.5, 0.23): the right sleeve end
    # at (0.9, 0.3) is 0.4 + 0.07 = 0.47 away
    early = fold_progress(mk(sleeve_r=(0.9, 0.3), hem_r=(0.675, 0.23), hem_l=(0.325, 0.23)))
    assert early == {"sleeves_in": 1, "hem_up": True, "fold_stage": 1, "is_success": False}
    both_out = fold_progress(mk(sleeve_r=(0.9, 0.3), sleeve_l=(0.1, 0.3), hem_r=(0.675, 0.23),
                                hem_l=(0.325, 0.23)))
    assert both_out["fold_stage"] == 0 and both_out["hem_up"] is True


@pytest.fixture(scope="module")
def shirt():
    env = TShirtEnv()
    yield env
    env.close()


def shirt_image(sleeve_r=None, sleeve_l=None, hem_r=None, hem_l=None, body=(17, 68)):
    """The shirt's body (rows body[0]:body[1], cols 27:57) with 4 x 4 markers whose top-left
    pixels are given as (row, col); a 4 x 4 patch at (r0, c0) has its centroid at
    u = (c0 + 2) / 84, v = (r0 + 2) / 84."""
    img = canvas()
    paint(img, "shirt_front", body[0], body[1], 27, 57)
    for name, at in (("sleeve_r", sleeve_r), ("sleeve_l", sleeve_l), ("hem_r", hem_r),
                     ("hem_l", hem_l)):
        if at is not None:
            paint(img, f"marker_{name}", at[0], at[0] + 4, at[1], at[1] + 4)
    return img


def test_fold_stage_on_handmade_images(shirt):
    def stage(img):
        return shirt._reward_terms(shirt.labels(img))[1]

    hems = {"hem_r": (64, 54), "hem_l": (64, 26)}  # u = 56/84, 28/84, v = 66/84: c = (0.5, 0.786)
    # flat: sleeve ends at u = 76/84, 8/84, v = 24/84: 34/84 + 42/84 = 0.905 from c
    t = stage(shirt_image(sleeve_r=(22, 74), sleeve_l=(22, 6), **hems))
    assert (t["fold_stage"], t["sleeves_in"], t["is_success"]) == (0, 0, False)
    # left sleeve end on the body at (40/84, 50/84): 2/84 + 16/84 = 0.214 -> 1
    t = stage(shirt_image(sleeve_r=(22, 74), sleeve_l=(48, 38), **hems))
    assert (t["fold_stage"], t["sleeves_in"]) == (1, 1)
    # right one at (46/84, 50/84): 4/84 + 16/84 = 0.238 -> 2; the hem still down:
    # |hem - target| = 0.008 + 0.578 for each corner -> term 0.012 < 0.592
    t = stage(shirt_image(sleeve_r=(48, 44), sleeve_l=(48, 38), **hems))
    assert (t["fold_stage"], t["hem_up"]) == (2, False)
    assert t["hem_term"] == pytest.approx(2 * (0.592 - abs(56 / 84 - 0.675) - (66 / 84 - 0.208)))
    # folded: sleeves covered (not painted), the hem up with its corners at v = 18/84
    t = stage(shirt_image(hem_r=(16, 54), hem_l=(16, 26), body=(17, 40)))
    assert (t["fold_stage"], t["sleeves_in"], t["hem_up"], t["is_success"]) == (3, 2, True, True)
    # the same with the right sleeve end showing at the far right, (76/84, 24/84):
    # c = (0.5, 0.214): 34/84 + 6/84 = 0.476 > 0.4 -> only the first step counts
    t = stage(shirt_image(sleeve_r=(22, 74), hem_r=(16, 54), hem_l=(16, 26), body=(17, 40)))
    assert (t["fold_stage"], t["sleeves_in"], t["hem_up"], t["is_success"]) == (1, 1, True, False)
    # a 2-pixel speck of sleeve colour is below marker_min_pixels (3): hidden, folded in
    img = shirt_image(hem_r=(16, 54), hem_l=(16, 26), body=(17, 40))
    paint(img, "marker_sleeve_r", 22, 23, 74, 76)
    assert stage(img)["fold_stage"] == 3


def test_tshirt_start_and_expert_fold(shirt):
    _, info = shirt.reset(seed=0)
    assert (info["fold_stage"], info["sleeves_in"], info["hem_up"], info["is_success"]) == \
        (0, 0, False, False)
    stages = []
    for _ in range(4):
        _, _, _, trunc, info = shirt.step(shirt.expert_action())
        assert not trunc
        stages.append(info["fold_stage"])
    # measured: one sleeve in, both, the hem up (a sleeve end left showing at the fold's edge,
    # 0.42 from the hem centre: stage 1 with hem_up), tucked in: folded
    assert stages[:2] == [1, 2]
    assert stages[3] == 3 and info["is_success"] is True and info["hem_up"] is True


# ----------------------------------------------------------------------------- all envs
@pytest.mark.parametrize("env_id", ["dpnlab/Reacher-v0", "dpnlab/Handkerchief-v0",
                                    "dpnlab/TShirt-v0"])
def test_every_env_reports_is_success_at_reset_and_step(env_id):
    keys = {"dpnlab/Reacher-v0": ("distance",), "dpnlab/Handkerchief-v0": ("flipped",),
            "dpnlab/TShirt-v0": ("fold_stage", "sleeves_in", "hem_up")}[env_id]
    env = gym.make(env_id, max_episode_steps=1)
    _, info = env.reset(seed=0)
    infos = [info, env.step(0)[4]]
    for info in infos:
        assert type(info["is_success"]) is bool
        for k in keys:
            assert k in info
    env.close()
