"""Colour segmentation, marker detection and the t-shirt reward on hand-made images.

No simulation here: images are painted with numpy at known places, expected values are
computed by hand in the comments.
"""

import math

import numpy as np
import pytest
from dpnlab_tasks.cloth.markers import (
    Marker,
    find_marker,
    fraction,
    palette_rgb,
    rasterize,
    segment,
)
from dpnlab_tasks.cloth.tshirt import TShirtEnv, shirt_reward

NAMES = TShirtEnv.label_names  # table, shirt_front, shirt_back, 4 markers
H = 84


def blank() -> np.ndarray:
    img = np.empty((H, H, 3), np.uint8)
    img[:] = palette_rgb("table")
    return img


def paint(img, name, r0, r1, c0, c1, shade=1.0):
    img[r0:r1, c0:c1] = np.clip(palette_rgb(name) * shade, 0, 255).astype(np.uint8)


def test_palette_colours_are_what_the_renderer_draws():
    # measured once from a flat render of the scene (see tasks/cloth/scene.py)
    for name, seen in (("red", (255, 32, 32)), ("green", (32, 198, 51)),
                       ("table", (198, 191, 178))):
        assert np.abs(palette_rgb(name).astype(int) - seen).max() <= 2, name


def test_segment_labels_each_colour_and_tolerates_shading():
    img = blank()
    paint(img, "shirt_front", 10, 20, 10, 20)
    paint(img, "shirt_back", 10, 20, 30, 40)
    paint(img, "marker_sleeve_r", 30, 34, 30, 34, shade=0.7)  # a darker, tilted patch
    paint(img, "marker_hem_l", 50, 52, 60, 63)
    img[70, 70] = (0, 0, 0)  # too dark for anything
    lab = segment(img, NAMES)
    assert lab[0, 0] == NAMES.index("table")
    assert lab[15, 15] == NAMES.index("shirt_front")
    assert lab[15, 35] == NAMES.index("shirt_back")
    assert (lab[30:34, 30:34] == NAMES.index("marker_sleeve_r")).all()
    assert (lab[50:52, 60:63] == NAMES.index("marker_hem_l")).all()
    assert lab[70, 70] == -1


def test_red_fraction_of_a_handmade_image():
    names = ["table", "green", "red"]
    img = np.empty((H, H, 3), np.uint8)
    img[:] = palette_rgb("table")
    paint(img, "green", 20, 40, 20, 50)  # 600 px
    paint(img, "red", 40, 61, 20, 40)  # 420 px
    lab = segment(img, names)
    assert fraction(lab, names.index("red")) == pytest.approx(420 / H**2)
    assert fraction(lab, names.index("green")) == pytest.approx(600 / H**2)


def test_find_marker_centroid_and_visibility_threshold():
    lab = np.full((H, H), -1, np.int16)
    lab[20:24, 70:74] = 5  # 16 px, centre column 71.5, row 21.5
    m = find_marker(lab, 5, min_pixels=3)
    assert m.visible and m.pixels == 16
    assert m.position == pytest.approx(((71.5 + 0.5) / H, (21.5 + 0.5) / H))
    lab2 = np.full((H, H), -1, np.int16)
    lab2[5, 5] = lab2[5, 6] = 5  # 2 px < 3: not visible
    assert not find_marker(lab2, 5, min_pixels=3).visible
    assert not find_marker(lab2, 4, min_pixels=3).visible  # absent colour


def _markers(**spec):
    """spec: name -> (u, v) or None (hidden)."""
    out = {}
    for k in ("sleeve_r", "sleeve_l", "hem_r", "hem_l"):
        p = spec.get(k)
        out[k] = Marker(position=p if p else (math.nan, math.nan), pixels=10 if p else 0,
                        visible=p is not None)
    return out


def test_shirt_reward_all_visible_hand_computed():
    mk = _markers(sleeve_r=(0.9, 0.3), sleeve_l=(0.1, 0.3), hem_r=(0.675, 0.8),
                  hem_l=(0.325, 0.8))
    # c = (0.5, 0.8); |(0.9,0.3)-c| = 0.4 + 0.5 = 0.9, the same for the left: sleeve = -1.8
    # hem at its initial place: sum(|init-target| - |hem-target|) = 0
    r, t = shirt_reward(mk)
    assert t["sleeve_term"] == pytest.approx(-1.8)
    assert t["hem_term"] == pytest.approx(0.0)
    assert r == pytest.approx(-1.8)


def test_shirt_reward_hem_halfway_up():
    mk = _markers(sleeve_r=(0.55, 0.6), sleeve_l=(0.45, 0.6), hem_r=(0.675, 0.5),
                  hem_l=(0.325, 0.5))
    # c = (0.5, 0.5): sleeves 0.05 + 0.1 = 0.15 each -> -0.3
    # hem: |init - target| = 0.592; |hem - target| = 0.292 -> 0.3 each -> +0.6
    r, t = shirt_reward(mk)
    assert t["sleeve_term"] == pytest.approx(-0.3)
    assert t["hem_term"] == pytest.approx(0.6)
    assert r == pytest.approx(0.3)


def test_shirt_reward_hidden_markers():
    # hem folded over (hem markers hidden): sleeve term 1, no hem term
    assert shirt_reward(_markers(sleeve_r=(0.5, 0.5)))[0] == pytest.approx(1.0)
    assert shirt_reward(_markers())[0] == pytest.approx(1.0)
    # one sleeve hidden: only the visible one counts; c is the mean of the visible hems
    mk = _markers(sleeve_l=(0.2, 0.3), hem_l=(0.325, 0.8))
    # c = (0.325, 0.8): |(0.2,0.3)-c| = 0.125 + 0.5 = 0.625; hem_l at init: +0
    assert shirt_reward(mk)[0] == pytest.approx(-0.625)


def test_shirt_reward_finished_fold_keeps_the_hem_term():
    # sleeves folded in and covered by the hem folded up over them: a hidden sleeve counts
    # as folded (sleeve term 0) and the hem term is added although no sleeve is seen
    mk = _markers(hem_r=(0.675, 0.5), hem_l=(0.325, 0.5))
    # hem halfway up: 0.592 - 0.292 = 0.3 each
    r, t = shirt_reward(mk)
    assert t["sleeve_term"] == pytest.approx(0.0)
    assert t["hem_term"] == pytest.approx(0.6)
    assert r == pytest.approx(0.6)
    # hem corners at (0.65, 0.25) and (0.35, 0.22): |hem - target| = 0.025 + 0.042 = 0.067
    # and 0.025 + 0.012 = 0.037 -> hem term 0.592 - 0.067 + 0.592 - 0.037 = 1.08
    r, t = shirt_reward(_markers(hem_r=(0.65, 0.25), hem_l=(0.35, 0.22)))
    assert r == pytest.approx(1.08) and t["sleeve_term"] == 0.0
    # the perfect fold is the best the reward gives: 2 x 0.592 = 1.184 (> 1, the hidden-hem value)
    assert shirt_reward(_markers(hem_r=(0.675, 0.208), hem_l=(0.325, 0.208)))[0] == \
        pytest.approx(1.184)
    # the order of the stages: flat -1.8 < sleeves in -0.3 < hem folded over them 1.08
    flat = shirt_reward(_markers(sleeve_r=(0.9, 0.3), sleeve_l=(0.1, 0.3), hem_r=(0.675, 0.8),
                                 hem_l=(0.325, 0.8)))[0]
    sleeves_in = shirt_reward(_markers(sleeve_r=(0.55, 0.7), sleeve_l=(0.45, 0.7),
                                       hem_r=(0.675, 0.8), hem_l=(0.325, 0.8)))[0]
    # sleeves in: c = (0.5, 0.8), 0.05 + 0.1 = 0.15 each -> -0.3; hem at init: 0
    assert flat == pytest.approx(-1.8) and sleeves_in == pytest.approx(-0.3)
    # one sleeve still showing beside the folded hem: c = (0.5, 0.235),
    # |(0.7, 0.45) - c| = 0.2 + 0.215 = 0.415 -> 1.08 - 0.415 = 0.665
    mk = _markers(sleeve_r=(0.7, 0.45), hem_r=(0.65, 0.25), hem_l=(0.35, 0.22))
    assert shirt_reward(mk)[0] == pytest.approx(0.665)


def test_tshirt_reward_from_a_handmade_image():
    img = blank()
    paint(img, "shirt_front", 17, 68, 27, 57)  # the body, under the markers
    # 4x4 markers: centre (col+0.5)/84 with col = c0 + 1.5
    paint(img, "marker_sleeve_r", 22, 26, 74, 78)  # u = 76/84, v = 24/84
    paint(img, "marker_sleeve_l", 22, 26, 6, 10)  # u = 8/84,  v = 24/84
    paint(img, "marker_hem_r", 64, 68, 54, 58)  # u = 56/84, v = 66/84
    paint(img, "marker_hem_l", 64, 68, 26, 30)  # u = 28/84, v = 66/84
    env_names = NAMES
    lab = segment(img, env_names)
    from dpnlab_tasks.cloth.markers import find_markers

    found = find_markers(lab, env_names, [f"marker_{k}" for k in
                                          ("sleeve_r", "sleeve_l", "hem_r", "hem_l")], 3)
    mk = {k[len("marker_"):]: v for k, v in found.items()}
    assert mk["sleeve_r"].position == pytest.approx((76 / 84, 24 / 84))
    assert mk["hem_l"].position == pytest.approx((28 / 84, 66 / 84))
    # c = (42/84, 66/84) = (0.5, 0.7857); sleeves: |76-42|/84 + |24-66|/84 = 76/84 each
    # -> sleeve term = -152/84; hem: init-target = 0.592 each;
    # |hem_r - target_r| = |56/84 - 0.675| + |66/84 - 0.208|, likewise left
    hr = abs(56 / 84 - 0.675) + abs(66 / 84 - 0.208)
    hl = abs(28 / 84 - 0.325) + abs(66 / 84 - 0.208)
    expected = -152 / 84 + (0.592 - hr) + (0.592 - hl)
    assert shirt_reward(mk)[0] == pytest.approx(expected)
    # hide the hem markers (painted over with shirt): reward 1
    paint(img, "shirt_front", 64, 68, 26, 58)
    lab = segment(img, env_names)
    found = find_markers(lab, env_names, [f"marker_{k}" for k in
                                          ("sleeve_r", "sleeve_l", "hem_r", "hem_l")], 3)
    assert shirt_reward({k[len("marker_"):]: v for k, v in found.items()})[0] == 1.0
    # the finished fold as an image: sleeves covered (painted over), hem markers near the
    # top: 4x4 patches centred at u = 56/84, 28/84, v = 18/84
    img = blank()
    paint(img, "shirt_front", 17, 40, 27, 57)
    paint(img, "marker_hem_r", 16, 20, 54, 58)
    paint(img, "marker_hem_l", 16, 20, 26, 30)
    lab = segment(img, env_names)
    found = find_markers(lab, env_names, [f"marker_{k}" for k in
                                          ("sleeve_r", "sleeve_l", "hem_r", "hem_l")], 3)
    r, t = shirt_reward({k[len("marker_"):]: v for k, v in found.items()})
    hr = abs(56 / 84 - 0.675) + abs(18 / 84 - 0.208)
    hl = abs(28 / 84 - 0.325) + abs(18 / 84 - 0.208)
    assert t["sleeve_term"] == 0.0
    assert r == pytest.approx((0.592 - hr) + (0.592 - hl))
    assert r > 1.1


def test_rasterize_square_and_occlusion():
    # a square u, v in [0.25, 0.75] (two triangles, label 1) and a triangle (label 2)
    # overlapping its upper-left part: (0.2, 0.2), (0.7, 0.2), (0.2, 0.7)
    uv = np.array([[0.25, 0.25], [0.75, 0.25], [0.75, 0.75], [0.25, 0.75],
                   [0.2, 0.2], [0.7, 0.2], [0.2, 0.7]])
    tris = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    labels = np.array([1, 1, 2])
    near = rasterize(uv, np.array([1.0, 1, 1, 1, 0.5, 0.5, 0.5]), tris, labels, 8)
    far = rasterize(uv, np.array([1.0, 1, 1, 1, 2.0, 2.0, 2.0]), tris, labels, 8)
    # pixel (r, c) has centre ((c + 0.5) / 8, (r + 0.5) / 8)
    # (2, 2): centre (0.3125, 0.3125) is inside both: the nearer one wins
    assert near[2, 2] == 2 and far[2, 2] == 1
    # (5, 5): centre (0.6875, 0.6875) is in the square only
    assert near[5, 5] == 1 and far[5, 5] == 1
    # (1, 2): centre (0.3125, 0.1875) is above the square (v < 0.2): nothing
    assert near[1, 2] == -1
    # the square covers columns/rows 2..5: 16 px, all labelled in the far case
    assert (far[2:6, 2:6] >= 1).all() and np.count_nonzero(far == 1) == 16
    assert near[7, 7] == -1
