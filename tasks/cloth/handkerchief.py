"""Flipping a two-toned handkerchief (paper §6.1, Table 2).

A square cloth lies flat on the table, green side up; the other face is red. The reward is
the share of red pixels in the whole 84x84 top-camera image (0 at the start; a fully flipped
0.3 m cloth under the default 0.7 m camera view gives ~0.19).

Actions (``Discrete(36)``): ``a = p * 6 + d``.

* ``p`` in [0, 6): pick point ``p = row * 3 + col`` of a 2x3 grid laid over the cloth's
  current bounding box in the image (computed from the projected vertices), inset by
  ``pick_inset`` of the box on every side; row 0 is the top of the image (world +y),
  col 0 the left (world -x).
* ``d`` in [0, 6): drop point ``d = row * 3 + col`` of a fixed 2x3 grid of table points at
  image coordinates ``u = 0.5 + drop_extent * (col - 1)``, ``v = 0.5 + drop_extent * (2 * row - 1)``.

The gripper grasps the top-layer vertex nearest the pick point, lifts it, carries it over
the drop point, lowers and releases it (:mod:`tasks.cloth.primitive`).

Outcome (the info of ``reset`` and of every ``step``; the paper's "turned about 80 % of the
handkerchief over in about 15 steps"):

* ``info["flipped"]``: the share of the cloth's area that shows red, = red pixels of the
  current label image / cloth pixels (green + red) of the label image at the episode's start
  (counted at reset and kept: :attr:`HandkerchiefEnv.cloth_pixels0`). 0 at the flat start,
  about 1 once the whole cloth is turned over and spread. Unlike the reward it does not
  depend on how much of the image the cloth fills, and a fold that doubles the cloth
  up shows at most half of it red (the covered half is gone from view). It is not clipped:
  a red face lifted nearer the camera or stretched can read slightly above 1. The labels are
  the reward's (``reward_source``: segmented image or rasterised state), at ``obs_size``.
* ``info["is_success"]``: ``flipped >= success_flipped`` (default 0.8, the paper's 80 %).

Measured (seeds 0-2, flat start): ``flipped`` after 15 steps -- demonstrator 0.15, 0.57,
0.18; random 0.67, 0.27, 0.34; the most any of these six episodes showed in 30 steps was 0.72,
so none succeeded. A whole-cloth flip exists (a mirrored flat cloth reads 1.0 +- 0.03).
"""

from __future__ import annotations

import numpy as np

from .base import ClothEnv, check_float, check_int
from .markers import fraction
from .scene import SceneSpec, handkerchief_scene

#: Default ``success_flipped``: the paper's "about 80 % of the handkerchief over" (§6.1.2).
SUCCESS_FLIPPED = 0.8


def flipped_share(labels: np.ndarray, red: int, cloth_pixels0: int) -> float:
    """Red pixels of ``labels`` over ``cloth_pixels0`` (the cloth's pixels at the start);
    0.0 when the start showed no cloth (``cloth_pixels0 <= 0``)."""
    if cloth_pixels0 <= 0:
        return 0.0
    return float(np.count_nonzero(labels == red)) / float(cloth_pixels0)


class HandkerchiefEnv(ClothEnv):
    """``dpnlab/Handkerchief-v0``. Constructor keywords (all optional) are the task's
    parameters; see :class:`tasks.cloth.base.ClothEnv` for the shared ones.
    ``success_flipped`` in (0, 1] (0.8): the ``flipped`` share at which ``is_success``
    holds (module docstring: Outcome).

    Info of ``reset`` and ``step``: ``red_fraction`` (the reward: red pixels / all pixels),
    ``green_fraction``, ``flipped`` and ``is_success`` (the outcome), ``unstable``."""

    n_pick = 6
    n_drop = 6
    label_names = ("table", "green", "red")
    outcome_keys = ("is_success", "flipped")

    def __init__(
        self,
        *,
        cloth_size: float = 0.3,
        vertex_count: int = 11,
        mass: float = 0.03,
        view_size: float = 0.7,
        pick_inset: float = 0.1,
        drop_extent: float = 0.25,
        demo_noise: float = 0.3,
        success_flipped: float = SUCCESS_FLIPPED,
        **kwargs,
    ):
        self.cloth_size = check_float(cloth_size, "cloth_size", 0.02, 2.0)
        self.vertex_count = check_int(vertex_count, "vertex_count", 3, 41)
        self.mass = check_float(mass, "mass", 1e-4, 100.0)
        self.view_size = check_float(view_size, "view_size", 0.05, 5.0)
        self.pick_inset = check_float(pick_inset, "pick_inset", 0.0, 0.49)
        self.drop_extent = check_float(drop_extent, "drop_extent", 0.0, 0.5)
        self.demo_noise = check_float(demo_noise, "demo_noise", 0.0, 1.0)
        self.success_flipped = check_float(success_flipped, "success_flipped", 0.0, 1.0,
                                           lo_open=True)
        #: cloth pixels (green + red) of the label image at the episode's start (set at reset)
        self.cloth_pixels0 = 0
        super().__init__(**kwargs)

    def _build_scene(self, physics: dict) -> SceneSpec:
        return handkerchief_scene(
            cloth_size=self.cloth_size,
            vertex_count=self.vertex_count,
            mass=self.mass,
            view_size=self.view_size,
            **physics,
        )

    # ------------------------------------------------------------------ action grids
    def pick_points(self) -> np.ndarray:
        uv = self.vertex_uv()
        (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
        k = self.pick_inset
        pts = []
        for row in range(2):
            for col in range(3):
                pts.append((u0 + (u1 - u0) * (k + (1 - 2 * k) * col / 2),
                            v0 + (v1 - v0) * (k + (1 - 2 * k) * row)))
        return np.asarray(pts)

    def drop_points(self) -> np.ndarray:
        e = self.drop_extent
        return np.asarray([(0.5 + e * (col - 1), 0.5 + e * (2 * row - 1))
                           for row in range(2) for col in range(3)])

    _ROW = ("top", "bottom")
    _COL = ("left", "middle", "right")

    def _pick_name(self, p: int) -> str:
        return f"{self._ROW[p // 3]} {self._COL[p % 3]} of the cloth"

    def _drop_name(self, d: int) -> str:
        return f"{self._ROW[d // 3]} {self._COL[d % 3]} of the table"

    # ------------------------------------------------------------------ reward
    def _start_episode(self, labels: np.ndarray) -> None:
        cloth = np.isin(labels, (self.label_names.index("green"), self.label_names.index("red")))
        self.cloth_pixels0 = int(np.count_nonzero(cloth))

    def _reward_terms(self, labels: np.ndarray) -> tuple[float, dict]:
        red_i = self.label_names.index("red")
        red = fraction(labels, red_i)
        green = fraction(labels, self.label_names.index("green"))
        flipped = flipped_share(labels, red_i, self.cloth_pixels0)
        return red, {"red_fraction": red, "green_fraction": green, "flipped": flipped,
                     "is_success": bool(flipped >= self.success_flipped)}

    # ------------------------------------------------------------------ demonstrator
    def demo_action(self, rng: np.random.Generator) -> int:
        """Noisy heuristic: with probability ``demo_noise`` a random action; otherwise pick
        one of the pick points that lie on green (a part not yet turned over), preferring
        corners, and drop it at the table point farthest across the cloth's centre, which
        turns that part over. With no green under any pick point it makes the smallest move
        it can (pick and drop points closest together) to keep what it has. It turns much of
        the cloth over in a few steps but is far from optimal: it ignores how the cloth lies
        and often crumples or partly undoes earlier folds."""
        n = self.action_space.n
        if rng.random() < self.demo_noise or self._labels is None:
            return int(rng.integers(n))
        labels = self._labels
        size = labels.shape[0]
        picks = self.pick_points()
        drops = self.drop_points()
        green = self.label_names.index("green")
        idx = np.clip((picks * size).astype(int), 0, size - 1)
        on_green = [p for p in range(self.n_pick) if labels[idx[p, 1], idx[p, 0]] == green]
        if not on_green:
            dist = ((picks[:, None, :] - drops[None, :, :]) ** 2).sum(-1)
            p, d = np.unravel_index(int(np.argmin(dist)), dist.shape)
            return self.action_index(int(p), int(d))
        corners = [p for p in on_green if p % 3 != 1]
        pool = corners if corners and rng.random() < 0.7 else on_green
        p = int(rng.choice(pool))
        centre = self.vertex_uv().mean(axis=0)
        score = (drops - picks[p]) @ (centre - picks[p])
        d = int(np.argmax(score))
        return self.action_index(p, d)
