"""Folding a t-shirt (paper §6.2, Table 3, Algorithm 3).

A T-shaped cloth (body and two sleeves, one sheet) lies flat on the table, neck at the top
of the image, hem at the bottom. Four colour markers are painted on it: yellow on the right
sleeve's end, magenta on the left sleeve's end, cyan on the right hem corner, orange on the
left hem corner (right/left as seen in the image). With ``marker_faces="both"`` (default)
they are painted on both faces, so a marker disappears only when cloth covers it; with
``"front"`` they are on the face that is up at the start only, like stickers, so a marker
also disappears when its part of the shirt is turned over (this makes the reward's
"hem not visible: 1" branch easy to reach by crumpling: a random policy then scores higher
than the demonstrator). The scene is sized so that the hem corners start at Algorithm 3's
``InitHemR/L`` image coordinates.

Actions (``Discrete(200)``): ``a = p * 20 + d``.

* ``p`` in [0, 10): pick point ``p = row * 5 + col`` of a 2x5 grid laid over the shirt's
  current bounding box in the image (inset by ``pick_inset``), each point then moved to the
  nearest point of the shirt (its nearest projected vertex), so every pick lands on cloth;
  row 0 is the top of the image, col 0 the left.
* ``d`` in [0, 20): drop point ``d = row * 5 + col`` of a fixed 5x4 table grid (5 columns,
  4 rows) at ``u`` in (0.15, 0.325, 0.5, 0.675, 0.85), ``v`` in (0.208, 0.4, 0.6, 0.8),
  which contains Algorithm 3's hem targets (0.325, 0.208) and (0.675, 0.208).

Reward: :func:`shirt_reward` on the markers found by colour segmentation of the
observation (``reward_source="image"``) or by rasterising the vertex positions
(``reward_source="state"``).

Outcome (the info of ``reset`` and of every ``step``; the paper's "Dueling DPN init folded
it ... Dueling DQN could only achieve the first step"): :func:`fold_progress` on the same
markers as the reward gives

* ``info["sleeves_in"]`` (0-2): sleeves folded in: a sleeve marker hidden (covered, as the
  reward reads it), or seen within :data:`SLEEVE_IN_DISTANCE` (L1) of the hem centre;
* ``info["hem_up"]``: both hem markers seen and the hem term at least
  :data:`HEM_UP_TERM` (the corners, together, at least half of the way up to TargetHem);
* ``info["fold_stage"]`` (0-3): how many of Algorithm 3's steps are done, *in order*:
  ``sleeves_in``, plus 1 for ``hem_up`` once both sleeves are in;
* ``info["is_success"]``: ``fold_stage == 3``, the shirt folded.

Measured, ``fold_stage`` after each of T = 8 steps from the flat start (seeds 0-3): expert
1, 2, 1, 3, 3, 3, 3, 3 every seed (its hem fold leaves a sleeve end showing at the fold's edge,
0.42 from the hem centre, which its next step tucks in); demonstrator final 2, 3, 2, 2;
random final 1, 1, 1, 0 (random drops crumple the shirt over a sleeve end, and a hidden sleeve
counts as folded in, as the reward reads it: random play reaches 2 on the way).

Scripted policies: :meth:`TShirtEnv.demo_action` (the noisy non-expert demonstrator used by
``dpnlab demo`` and ``init=demo``) and :meth:`TShirtEnv.expert_action` (a good scripted
policy, the reference). Mean step reward over T = 8 from the flat start (seeds 0-7):
random -0.42, demonstrator -0.20, expert +0.26.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .base import ClothEnv, check, check_float, check_int
from .markers import Marker, find_markers
from .scene import SceneSpec, tshirt_scene

INIT_HEM = {"hem_r": (0.675, 0.8), "hem_l": (0.325, 0.8)}
TARGET_HEM = {"hem_r": (0.675, 0.208), "hem_l": (0.325, 0.208)}
SLEEVES = ("sleeve_r", "sleeve_l")
HEMS = ("hem_r", "hem_l")
MARKERS = SLEEVES + HEMS


def _l1(a, b) -> float:
    return float(abs(a[0] - b[0]) + abs(a[1] - b[1]))


def shirt_reward(markers: Mapping[str, Marker]) -> tuple[float, dict]:
    """The t-shirt reward: Algorithm 3 of the paper as we read it (**ours**; see below for
    where it departs from DESIGN.md's first reading).

    ``markers`` maps ``sleeve_r, sleeve_l, hem_r, hem_l`` to objects with ``position``
    (u, v) in normalised image coordinates and ``visible`` (bool). Returns the reward and its
    terms. With ``|.|`` the L1 norm:

    * **sleeve term** -- if a hem marker is visible: ``c`` = mean position of the visible hem
      markers and the term is ``-sum(|sleeve - c|)`` over the *visible* sleeve markers; a
      sleeve marker that cannot be seen has been folded in and covered and counts 0, its best
      value (the paper's listing leaves that case open). If no hem marker is visible (the hem
      is folded over) the term is ``1``, as in the listing.
    * **hem term** -- ``sum(|InitHem - TargetHem| - |hem - TargetHem|)`` over the visible hem
      markers (0 for a hidden one), 0 ... 2 x 0.592 as the hem corners move from their start
      to their targets.

    reward = sleeve term + hem term.

    The listing adds the hem term only ``if Detect sleeve marker``. Taken literally, the
    finished fold -- sleeves folded onto the body, then the hem folded up over them, which
    hides the sleeve markers -- would lose its hem reward and score 0, less than a
    half-done fold. We read a hidden sleeve marker as that sleeve's goal achieved (folded in),
    as the sleeve term already does, so the condition "the sleeve is seen, or it is folded in
    and covered" holds for every sleeve and the hem term is always added. Values: flat start
    about -1.6; sleeves on the body centre about -0.4; the finished fold (sleeves hidden,
    hem corners at their targets) up to 1.18, the most the reward gives.
    """
    hems = [k for k in HEMS if markers[k].visible]
    sleeves = [k for k in SLEEVES if markers[k].visible]
    if hems:
        c = np.mean([markers[k].position for k in hems], axis=0)
        sleeve_term = -sum(_l1(markers[s].position, c) for s in sleeves)
    else:
        sleeve_term = 1.0
    hem_term = sum(_l1(INIT_HEM[k], TARGET_HEM[k]) - _l1(markers[k].position, TARGET_HEM[k])
                   for k in hems)
    return float(sleeve_term + hem_term), {"sleeve_term": float(sleeve_term),
                                           "hem_term": float(hem_term)}


#: A visible sleeve marker counts as folded in within this L1 distance of the hem centre:
#: half the flat start's 0.80 (the sleeve end at least half of the way in). Measured from the
#: flat start (seed 0): the scripted expert's first two steps leave the sleeve ends 0.27 and
#: 0.34 from the hem centre, the demonstrator's 0.14-0.32.
SLEEVE_IN_DISTANCE = 0.4
#: The hem counts as up when both hem markers are seen and the hem term is at least this:
#: |InitHem - TargetHem| = 0.592, half the term's best (1.184), i.e. the two corners on average
#: at least half of the way from InitHem to TargetHem (the expert's hem fold: 0.85).
HEM_UP_TERM = _l1(INIT_HEM["hem_r"], TARGET_HEM["hem_r"])


def fold_progress(markers: Mapping[str, Marker]) -> dict:
    """How far the fold of Algorithm 3 is (sleeves first, then the hem), from the markers the
    reward reads (``markers`` as for :func:`shirt_reward`). Returns ``sleeves_in`` (0-2),
    ``hem_up`` (bool), ``fold_stage`` (0-3) and ``is_success`` (``fold_stage == 3``).

    * A sleeve is **in** when its marker is hidden -- covered by cloth folded onto it, the
      reading :func:`shirt_reward` gives a hidden sleeve (its best value) -- or seen within
      :data:`SLEEVE_IN_DISTANCE` (L1) of the hem centre ``c``, the mean of the visible hem
      markers (the point the reward's sleeve term measures from); with no hem marker seen,
      ``c`` is the hem's start centre (0.5, 0.8), the expert's fallback.
    * The hem is **up** when both hem markers are seen and the reward's hem term is at least
      :data:`HEM_UP_TERM`. Hidden hem markers are not "up", although the reward's sleeve term
      reads "no hem marker seen" as the hem folded over: here that would count crumpling the
      hem under the shirt (or, with ``marker_faces="front"``, turning it over anywhere) as a
      fold. So with ``marker_faces="front"`` a real hem fold, which hides its markers, is not
      seen as up either: the outcome is meant for the default ``"both"``.

    Stages count **in order**, not as a set: ``fold_stage = sleeves_in + (1 if sleeves_in ==
    2 and hem_up else 0)``. The two sleeves are interchangeable (either can be first), but the
    hem is Algorithm 3's last step, folded up over the sleeves folded in (the reward is built
    to "fold the hem after folding the sleeve"): a hem folded up with a sleeve still out is a
    different, unfinished shape, not two thirds of the fold. Counted in order, a value means
    exactly one thing (``k`` = the first ``k`` steps of the sequence are done in this state),
    ``fold_stage == 3`` is the folded shirt, and the paper's "could only achieve the first
    step" reads as ``fold_stage == 1``. ``sleeves_in`` and ``hem_up`` are returned too, so a
    hem folded early is still seen. The stage is judged from the state alone: it does not
    know in which order the actions were taken.
    """
    hems = [k for k in HEMS if markers[k].visible]
    c = (np.mean([markers[k].position for k in hems], axis=0) if hems
         else np.mean([INIT_HEM[k] for k in HEMS], axis=0))
    sleeves_in = sum(1 for s in SLEEVES if not markers[s].visible
                     or _l1(markers[s].position, c) <= SLEEVE_IN_DISTANCE)
    hem_term = sum(_l1(INIT_HEM[k], TARGET_HEM[k]) - _l1(markers[k].position, TARGET_HEM[k])
                   for k in hems)
    hem_up = len(hems) == len(HEMS) and hem_term >= HEM_UP_TERM
    stage = sleeves_in + (1 if sleeves_in == len(SLEEVES) and hem_up else 0)
    return {"sleeves_in": int(sleeves_in), "hem_up": bool(hem_up), "fold_stage": int(stage),
            "is_success": stage == 3}


class TShirtEnv(ClothEnv):
    """``dpnlab/TShirt-v0``. Constructor keywords (all optional) are the task's parameters;
    see :class:`tasks.cloth.base.ClothEnv` for the shared ones.

    Info of ``reset`` and ``step``: ``shirt_reward``, ``sleeve_term``, ``hem_term`` (the
    reward), ``<marker>_visible``, the outcome ``fold_stage``, ``sleeves_in``, ``hem_up``,
    ``is_success`` (:func:`fold_progress`), ``unstable``."""

    n_pick = 10
    n_drop = 20
    label_names = ("table", "shirt_front", "shirt_back", *(f"marker_{k}" for k in MARKERS))
    outcome_keys = ("is_success", "fold_stage", "sleeves_in", "hem_up")
    DROP_U = (0.15, 0.325, 0.5, 0.675, 0.85)
    DROP_V = (0.208, 0.4, 0.6, 0.8)
    SLEEVE_TARGET = (0.5, 0.6)  # the demonstrator's sleeve drop when no hem marker is seen

    def __init__(
        self,
        *,
        view_size: float = 0.7,
        body_columns: int = 7,
        body_rows: int = 11,
        sleeve_columns: int = 4,
        mass: float = 0.06,
        marker_faces: str = "both",
        marker_min_pixels: int = 3,
        pick_inset: float = 0.05,
        demo_noise: float = 0.2,
        **kwargs,
    ):
        self.view_size = check_float(view_size, "view_size", 0.05, 5.0)
        self.body_columns = check_int(body_columns, "body_columns", 4, 41)
        self.body_rows = check_int(body_rows, "body_rows", 6, 61)
        self.sleeve_columns = check_int(sleeve_columns, "sleeve_columns", 3, 41)
        self.mass = check_float(mass, "mass", 1e-4, 100.0)
        check(marker_faces in ("front", "both"), "marker_faces",
              f"must be 'front' or 'both', got {marker_faces!r}")
        self.marker_faces = marker_faces
        self.marker_min_pixels = check_int(marker_min_pixels, "marker_min_pixels", 1)
        self.pick_inset = check_float(pick_inset, "pick_inset", 0.0, 0.49)
        self.demo_noise = check_float(demo_noise, "demo_noise", 0.0, 1.0)
        super().__init__(**kwargs)

    def _build_scene(self, physics: dict) -> SceneSpec:
        return tshirt_scene(
            view_size=self.view_size,
            body_vertices=(self.body_columns, self.body_rows),
            sleeve_vertices=self.sleeve_columns,
            mass=self.mass,
            marker_faces=self.marker_faces,
            **physics,
        )

    # ------------------------------------------------------------------ action grids
    def pick_points(self) -> np.ndarray:
        uv = self.vertex_uv()
        (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
        k = self.pick_inset
        grid = np.asarray([(u0 + (u1 - u0) * (k + (1 - 2 * k) * col / 4),
                            v0 + (v1 - v0) * (k + (1 - 2 * k) * row))
                           for row in range(2) for col in range(5)])
        nearest = np.argmin(((grid[:, None, :] - uv[None, :, :]) ** 2).sum(-1), axis=1)
        return uv[nearest]

    def drop_points(self) -> np.ndarray:
        return np.asarray([(u, v) for v in self.DROP_V for u in self.DROP_U])

    def _pick_name(self, p: int) -> str:
        return f"{('top', 'bottom')[p // 5]} row, column {p % 5} of the shirt"

    def _drop_name(self, d: int) -> str:
        u, v = self.drop_points()[d]
        return f"table at (u={u:.3f}, v={v:.3f})"

    # ------------------------------------------------------------------ reward
    def markers(self, labels: np.ndarray | None = None) -> dict[str, Marker]:
        labels = self._labels if labels is None else labels
        found = find_markers(labels, self.label_names, [f"marker_{k}" for k in MARKERS],
                             self.marker_min_pixels)
        return {k: found[f"marker_{k}"] for k in MARKERS}

    def _reward_terms(self, labels: np.ndarray) -> tuple[float, dict]:
        mk = self.markers(labels)
        r, terms = shirt_reward(mk)
        terms = {"shirt_reward": r, **terms}
        for k, m in mk.items():
            terms[f"{k}_visible"] = m.visible
        terms.update(fold_progress(mk))
        return r, terms

    # ------------------------------------------------------------------ scripted policies
    #: the hem counts as folded up once the mean v of its visible markers is above this
    HEM_FOLDED_V = 0.5
    #: the expert re-places a folded hem corner farther than this (L1) from its target
    EXPERT_HEM_TOL = 0.06
    #: the demonstrator leaves a sleeve end this close (L1) to the hem centre alone
    DEMO_SLEEVE_TOL = 0.2
    #: the demonstrator drops at one of the 2nd-4th nearest drop points this often
    DEMO_JITTER = 0.25
    #: the expert drops the sleeve ends this far (v) above the hem centre
    EXPERT_SLEEVE_UP = 0.2

    def _nearest_pick(self, picks: np.ndarray, uv) -> int:
        return int(np.argmin(((picks - np.asarray(uv)) ** 2).sum(-1)))

    def _nearest_drop(self, uv) -> int:
        return int(np.argmin(((self.drop_points() - np.asarray(uv)) ** 2).sum(-1)))

    def _smallest_move(self, picks: np.ndarray) -> int:
        dist = ((picks[:, None, :] - self.drop_points()[None, :, :]) ** 2).sum(-1)
        p, d = np.unravel_index(int(np.argmin(dist)), dist.shape)
        return self.action_index(int(p), int(d))

    def expert_action(self) -> int:
        """A good scripted policy (the reference the demonstrator is worse than), driven
        by the markers in the current image:

        1. while the hem is down (mean v of the visible hem markers below
           :attr:`HEM_FOLDED_V` in the image) and a sleeve marker is visible: pick the point
           nearest that sleeve's end (the one farther from the body centre first) and drop it
           on the body centre, 0.2 above the hem centre;
        2. then, while the hem is down: pick the bottom middle pick point (the hem's middle)
           and drop it at the table point above it at v = 0.208 (the hem targets' row),
           which folds the lower half of the shirt up over the sleeves;
        3. once folded: re-place the hem corner farthest from its TargetHem if it is more
           than :attr:`EXPERT_HEM_TOL` off; otherwise make the smallest move there is.
        """
        if self._labels is None:
            return 0
        mk = self.markers()
        picks = self.pick_points()
        hems = [k for k in HEMS if mk[k].visible]
        sleeves = [k for k in SLEEVES if mk[k].visible]
        hem_c = (np.mean([mk[h].position for h in hems], axis=0) if hems
                 else np.asarray(INIT_HEM["hem_r"]) / 2 + np.asarray(INIT_HEM["hem_l"]) / 2)
        hem_down = bool(hems) and hem_c[1] > self.HEM_FOLDED_V
        if hem_down:
            body_c = hem_c - np.array([0.0, self.EXPERT_SLEEVE_UP])
            if sleeves:
                k = max(sleeves, key=lambda s: _l1(mk[s].position, body_c))
                if _l1(mk[k].position, body_c) > 0.15:
                    p = self._nearest_pick(picks, mk[k].position)
                    return self.action_index(p, self._nearest_drop(body_c))
            return self.action_index(7, self._nearest_drop((hem_c[0], TARGET_HEM["hem_r"][1])))
        if sleeves and hems:  # a sleeve end sticking out of the fold: onto the hem centre
            k = max(sleeves, key=lambda s: _l1(mk[s].position, hem_c))
            if _l1(mk[k].position, hem_c) > 0.15:
                p = self._nearest_pick(picks, mk[k].position)
                return self.action_index(p, self._nearest_drop(hem_c))
        err = {h: _l1(mk[h].position, TARGET_HEM[h]) for h in hems}
        if err:
            h = max(err, key=err.get)
            if err[h] > self.EXPERT_HEM_TOL:
                p = self._nearest_pick(picks, mk[h].position)
                return self.action_index(p, self._nearest_drop(TARGET_HEM[h]))
        return self._smallest_move(picks)

    def demo_action(self, rng: np.random.Generator) -> int:
        """Scripted *non-expert* demonstrator: a noisy heuristic in the paper's order
        (sleeves, then hem). With probability ``demo_noise`` (0.2) a random action;
        otherwise, while the hem is down and a visible sleeve end is more than
        :attr:`DEMO_SLEEVE_TOL` from the body centre (0.2 above the hem centre), pick the
        point nearest a (random) such sleeve end and drop it near the body centre; then, while
        a hem corner is more than :attr:`EXPERT_HEM_TOL` from its TargetHem, pick the point
        nearest a (random) such corner and drop it near its target, one corner at a time
        (which drags the shirt about and leaves the sleeves showing, unlike the expert's
        single fold of the hem's middle); otherwise the smallest move. With probability
        :attr:`DEMO_JITTER` the drop is one of the 2nd-4th nearest points instead. Over
        T = 8 it averages about -0.2 per step, between random (about -0.4) and
        :meth:`expert_action` (about +0.26)."""
        n = self.action_space.n
        if rng.random() < self.demo_noise or self._labels is None:
            return int(rng.integers(n))
        mk = self.markers()
        picks = self.pick_points()
        drops = self.drop_points()
        sleeves = [k for k in SLEEVES if mk[k].visible]
        hems = [k for k in HEMS if mk[k].visible]
        hem_c = np.mean([mk[h].position for h in hems], axis=0) if hems else None
        body_c = (hem_c - np.array([0.0, self.EXPERT_SLEEVE_UP]) if hem_c is not None
                  else np.asarray(self.SLEEVE_TARGET))
        # sleeve ends already near the body centre are done
        sleeves = [k for k in sleeves if _l1(mk[k].position, body_c) > self.DEMO_SLEEVE_TOL]
        far = [h for h in hems if _l1(mk[h].position, TARGET_HEM[h]) > self.EXPERT_HEM_TOL]
        if sleeves and (hem_c is None or hem_c[1] > self.HEM_FOLDED_V):
            k = sleeves[int(rng.integers(len(sleeves)))]
            target = body_c
        elif far:
            k = far[int(rng.integers(len(far)))]
            target = np.asarray(TARGET_HEM[k])
        else:
            return self._smallest_move(picks)
        p = self._nearest_pick(picks, mk[k].position)
        order = np.argsort(((drops - target) ** 2).sum(-1))
        d = int(order[0] if rng.random() >= self.DEMO_JITTER else order[int(rng.integers(1, 4))])
        return self.action_index(p, d)
