"""Shared gymnasium environment for the two cloth tasks.

A step is one pick-and-drop (:mod:`tasks.cloth.primitive`): the action names a pick point
(which depends on where the cloth is now, so it is recomputed every step from the cloth's
image) and a drop point (fixed on the table). Observations are the top camera's RGB image.
Episodes never terminate; the training loop truncates them with ``TimeLimit``. A simulation
that goes unstable truncates the episode itself, with ``info["unstable"] = True`` and a
logged warning.

Coordinates. *Image coordinates* ``(u, v)`` are normalised to [0, 1]: ``u`` to the right
(world +x), ``v`` downwards (world -y), as in Algorithm 3 of the paper. The camera looks
straight down from ``(0, 0, camera_height)``, so a world point ``(x, y, z)`` projects to
``u = 0.5 + x / w(z)``, ``v = 0.5 - y / w(z)`` with ``w(z) = view_size * (H - z) / H``.

Subclasses supply the scene (:meth:`_build_scene`), the pick and drop points, the reward
(:meth:`_reward_terms`) and the scripted demonstrator (:meth:`demo_action`).

Outcome. The info of ``reset`` and of every ``step`` carries the task's outcome keys
(:attr:`ClothEnv.outcome_keys`, computed by :meth:`_reward_terms` from the same label image
as the reward), ``is_success`` (bool, SB3's convention) among them; read at an episode's last
step they are its outcome. After an unstable truncation (``info["unstable"]``) they repeat
the values of the last stable observation, the one that step returns.
"""

from __future__ import annotations

import logging
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from .drawing import draw_points
from .markers import rasterize, segment
from .primitive import PickAndDrop, PrimitiveParams
from .render import ClothRenderer
from .scene import SceneSpec

logger = logging.getLogger(__name__)


def check(cond: bool, name: str, what: str) -> None:
    """Raise ``ValueError("<name>: <what>")`` unless ``cond`` (dpnlab shows it as
    ``task.<name>: <what>``)."""
    if not cond:
        raise ValueError(f"{name}: {what}")


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def check_int(x: Any, name: str, lo: int, hi: int | None = None) -> int:
    check(_is_int(x), name, f"must be an integer, got {x!r}")
    check(x >= lo and (hi is None or x <= hi), name,
          f"must be in [{lo}, {hi if hi is not None else 'inf'}], got {x}")
    return int(x)


def check_float(x: Any, name: str, lo: float, hi: float | None = None,
                lo_open: bool = False) -> float:
    check(_is_num(x) and np.isfinite(x), name, f"must be a finite number, got {x!r}")
    ok_lo = x > lo if lo_open else x >= lo
    check(ok_lo and (hi is None or x <= hi), name,
          f"must be {'>' if lo_open else '>='} {lo}" + (f" and <= {hi}" if hi is not None else "")
          + f", got {x}")
    return float(x)


class ClothEnv(gym.Env):
    """Base class; see the module docstring. Not registered itself.

    Keyword arguments shared by both tasks (all optional; a bad value raises
    ``ValueError("<name>: <what is wrong>")``):

    * ``render_mode``: ``None`` or ``"rgb_array"`` (:meth:`render` then returns a
      ``render_size`` frame); ``obs_size`` (84) and ``render_size`` (336): image sides, px;
    * ``reward_source``: ``"image"`` (colour segmentation of the observation) or ``"state"``
      (the same label image rasterised from vertex positions);
    * ``perturbation`` in [0, 1]: random initial pose, up to 3 cm and 15 degrees times this
      (0: the paper's hand-spread start);
    * physics: ``friction`` (cloth, 0.8), ``table_friction`` (0.8), ``stiffness`` (Young's
      modulus of the bending elasticity, 2e4 Pa), ``thickness`` (2 mm), ``elastic_damping``
      (Rayleigh, 0.002 s), ``air_damping`` (per vertex dof, 5e-3 N s/m; calms contact
      jitter), ``timestep`` (0.01 s), ``solver_iterations`` (CG, 20);
    * the primitive: ``lift_height`` (0.12 m), ``gripper_speed`` (1.5 m/s), ``settle_steps``
      (25) and ``settle_velocity`` (0.05 m/s);
    * ``color_tolerance``: segmentation distance in normalised colour (0.25).
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 2}

    #: numbers of pick points and of drop points; set by subclasses
    n_pick: int = 0
    n_drop: int = 0
    #: palette names of the label images (see :mod:`tasks.cloth.markers`)
    label_names: tuple[str, ...] = ()
    #: info keys of the outcome, returned by :meth:`_reward_terms`; kept in the info of an
    #: unstable truncation (the last stable observation's values); extended by subclasses
    outcome_keys: ClassVar[tuple[str, ...]] = ("is_success",)

    def __init__(
        self,
        *,
        render_mode: str | None = None,
        reward_source: str = "image",
        perturbation: float = 0.0,
        obs_size: int = 84,
        render_size: int = 336,
        friction: float = 0.8,
        table_friction: float = 0.8,
        stiffness: float = 2e4,
        thickness: float = 0.002,
        elastic_damping: float = 0.002,
        air_damping: float = 5e-3,
        timestep: float = 0.01,
        solver_iterations: int = 20,
        lift_height: float = 0.12,
        gripper_speed: float = 1.5,
        settle_steps: int = 25,
        settle_velocity: float = 0.05,
        color_tolerance: float = 0.25,
    ):
        check(render_mode in (None, "rgb_array"), "render_mode",
              f"must be None or 'rgb_array', got {render_mode!r}")
        check(reward_source in ("image", "state"), "reward_source",
              f"must be 'image' or 'state', got {reward_source!r}")
        self.render_mode = render_mode
        self.reward_source = reward_source
        self.perturbation = check_float(perturbation, "perturbation", 0.0, 1.0)
        self.obs_size = check_int(obs_size, "obs_size", 16, 1024)
        self.render_size = check_int(render_size, "render_size", 64, 1024)
        self._physics = {
            "friction": check_float(friction, "friction", 0.0, lo_open=True),
            "table_friction": check_float(table_friction, "table_friction", 0.0, lo_open=True),
            "stiffness": check_float(stiffness, "stiffness", 0.0, lo_open=True),
            "thickness": check_float(thickness, "thickness", 0.0, lo_open=True),
            "damping": check_float(elastic_damping, "elastic_damping", 0.0),
            "timestep": check_float(timestep, "timestep", 0.0, lo_open=True),
            "solver_iterations": check_int(solver_iterations, "solver_iterations", 1, 1000),
        }
        self.air_damping = check_float(air_damping, "air_damping", 0.0)
        self.color_tolerance = check_float(color_tolerance, "color_tolerance", 0.0, 2.0,
                                           lo_open=True)
        self.primitive_params = PrimitiveParams(
            lift_height=check_float(lift_height, "lift_height", 0.0, lo_open=True),
            speed=check_float(gripper_speed, "gripper_speed", 0.0, lo_open=True),
            settle_steps=check_int(settle_steps, "settle_steps", 0, 100000),
            settle_velocity=check_float(settle_velocity, "settle_velocity", 0.0),
        )

        self.spec_: SceneSpec = self._build_scene(self._physics)
        self.model = mujoco.MjModel.from_xml_string(self.spec_.xml)
        self.model.dof_damping[:] = self.air_damping
        self.data = mujoco.MjData(self.model)
        self.primitive = PickAndDrop(self.model, self.primitive_params)
        mat = lambda n: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_MATERIAL, n)
        self._front_mat = np.array([mat(n) for n in self.spec_.front_material])
        self._back_mat = np.array([mat(n) for n in self.spec_.back_material])
        self._front_label = np.array([self.label_names.index(n) for n in self.spec_.front_material])
        self._back_label = np.array([self.label_names.index(n) for n in self.spec_.back_material])
        self.renderer = ClothRenderer(self.model, self.spec_.elements, self._front_mat,
                                      self._back_mat)
        # qpos address of each vertex's (x, y, z) slide joints, to set poses at reset
        vb = self.primitive.vert_body
        self._vert_qadr = np.array([self.model.jnt_qposadr[self.model.body_jntadr[b]] for b in vb])
        self._body_pos0 = self.model.body_pos[vb].copy()

        self.observation_space = spaces.Box(0, 255, (self.obs_size, self.obs_size, 3), np.uint8)
        self.action_space = spaces.Discrete(self.n_pick * self.n_drop)
        self._obs: np.ndarray | None = None
        self._labels: np.ndarray | None = None
        self._unstable = False
        self._last_outcome: dict = {}

    # ----------------------------------------------------------------- subclass hooks
    def _build_scene(self, physics: dict) -> SceneSpec:
        raise NotImplementedError

    def pick_points(self) -> np.ndarray:
        """(n_pick, 2) image coordinates (u, v) of the pick points in the current state."""
        raise NotImplementedError

    def drop_points(self) -> np.ndarray:
        """(n_drop, 2) image coordinates (u, v) of the (fixed) drop points."""
        raise NotImplementedError

    def _reward_terms(self, labels: np.ndarray) -> tuple[float, dict]:
        """Reward of a label image and its info terms, the :attr:`outcome_keys` among them."""
        raise NotImplementedError

    def _start_episode(self, labels: np.ndarray) -> None:
        """Called at reset with the start's label image, before its reward (a task keeps
        what its outcome compares against, e.g. the cloth's area at the start)."""

    def demo_action(self, rng: np.random.Generator) -> int:
        raise NotImplementedError

    # ----------------------------------------------------------------- geometry
    @property
    def cloth_height(self) -> float:
        return float(self.spec_.rest_positions[0, 2])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> image coordinates (N, 2) and depth (N,)."""
        h, s = self.spec_.camera_height, self.spec_.view_size
        depth = h - points[:, 2]
        w = s * depth / h
        uv = np.column_stack([0.5 + points[:, 0] / w, 0.5 - points[:, 1] / w])
        return uv, depth

    def unproject(self, uv: np.ndarray, z: float | None = None) -> np.ndarray:
        """Image coordinates (..., 2) -> world (x, y) on the horizontal plane at height ``z``."""
        h, s = self.spec_.camera_height, self.spec_.view_size
        z = self.cloth_height if z is None else z
        w = s * (h - z) / h
        uv = np.asarray(uv, dtype=float)
        return np.stack([(uv[..., 0] - 0.5) * w, (0.5 - uv[..., 1]) * w], axis=-1)

    def vertex_uv(self) -> np.ndarray:
        return self.project(self.data.flexvert_xpos)[0]

    # ----------------------------------------------------------------- actions
    def action_index(self, pick: int, drop: int) -> int:
        """Action id of (pick, drop): ``pick * n_drop + drop``."""
        if not (0 <= pick < self.n_pick and 0 <= drop < self.n_drop):
            raise ValueError(f"pick must be in [0, {self.n_pick}) and drop in [0, {self.n_drop}),"
                             f" got ({pick}, {drop})")
        return int(pick) * self.n_drop + int(drop)

    def split_action(self, a: int) -> tuple[int, int]:
        """Inverse of :meth:`action_index`: ``(a // n_drop, a % n_drop)``."""
        a = int(a)
        if not 0 <= a < self.n_pick * self.n_drop:
            raise ValueError(f"action must be in [0, {self.n_pick * self.n_drop}), got {a}")
        return a // self.n_drop, a % self.n_drop

    def action_meaning(self, a: int) -> str:
        p, d = self.split_action(a)
        return f"pick at point {p} ({self._pick_name(p)}), drop at point {d} ({self._drop_name(d)})"

    def _pick_name(self, p: int) -> str:
        return f"pick {p}"

    def _drop_name(self, d: int) -> str:
        return f"drop {d}"

    # ----------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.eq_active[self.primitive.eq_id] = 0
        d.mocap_pos[self.primitive.mocap_id] = self.primitive.park
        if self.perturbation > 0:
            self._perturb(d)
        mujoco.mj_forward(m, d)
        self._unstable = False
        obs = self._observe()
        self._start_episode(self._labels)
        _, terms = self._reward_terms(self._labels)
        self._keep_outcome(terms)
        return obs, self._info(terms)

    def _keep_outcome(self, terms: dict) -> None:
        self._last_outcome = {k: terms[k] for k in self.outcome_keys}

    def _perturb(self, d: mujoco.MjData) -> None:
        """Random planar pose: shift up to 3 cm x ``perturbation`` per axis, rotate up to
        15 degrees x ``perturbation`` about the cloth's centre (the paper: 0, spread by hand)."""
        rng = self.np_random
        rest = self.spec_.rest_positions
        centre = rest.mean(axis=0)
        ang = np.radians(15.0) * self.perturbation * rng.uniform(-1, 1)
        shift = 0.03 * self.perturbation * rng.uniform(-1, 1, size=2)
        c, s = np.cos(ang), np.sin(ang)
        rel = rest[:, :2] - centre[:2]
        new_xy = centre[:2] + rel @ np.array([[c, s], [-s, c]]) + shift
        for i, adr in enumerate(self._vert_qadr):
            d.qpos[adr : adr + 2] = new_xy[i] - self._body_pos0[i, :2]

    def step(self, action):
        if not self.action_space.contains(action) and not (
            _is_int(action) and 0 <= int(action) < self.action_space.n
        ):
            raise ValueError(f"action must be an integer in [0, {self.action_space.n}), got {action!r}")
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        if self._unstable:  # stepping on after an unstable truncation: nothing to simulate
            return self._obs, 0.0, False, True, self._info(dict(self._last_outcome), unstable=True)
        pick, drop = self.split_action(int(action))
        pick_xy = self.unproject(self.pick_points()[pick])
        drop_xy = self.unproject(self.drop_points()[drop], z=0.0)
        try:
            res = self.primitive(self.data, pick_xy, drop_xy)
            unstable, reason = res.unstable, res.reason
        except mujoco.FatalError as exc:  # pragma: no cover - mujoco errors are rare
            res, unstable, reason = None, True, f"MuJoCo error: {exc}"
        if unstable:
            self._unstable = True
            logger.warning("%s: simulation unstable (%s); truncating the episode",
                           type(self).__name__, reason)
            return self._obs, 0.0, False, True, self._info(dict(self._last_outcome), unstable=True,
                                                           unstable_reason=reason)
        obs = self._observe()
        reward, terms = self._reward_terms(self._labels)
        self._keep_outcome(terms)
        info = self._info(terms, grasped_vertex=res.grasped_vertex, sim_steps=res.steps)
        return obs, float(reward), False, False, info

    def _info(self, terms: dict, unstable: bool = False, **extra) -> dict:
        info = {"unstable": bool(unstable)}
        info.update(terms)
        info.update(extra)
        return info

    def _observe(self) -> np.ndarray:
        obs = self.renderer.render(self.data, self.obs_size)
        self._obs = obs
        self._labels = self.labels(obs)
        return obs

    def labels(self, image: np.ndarray | None = None) -> np.ndarray:
        """Label image for the reward: segmented ``image`` (default: the current observation)
        when ``reward_source="image"``, rasterised vertex positions when ``"state"``."""
        if self.reward_source == "state":
            return self.state_labels(self.obs_size)
        if image is None:
            image = self._obs if self._obs is not None else self.renderer.render(self.data, self.obs_size)
        return segment(image, self.label_names, max_distance=self.color_tolerance)

    def state_labels(self, size: int) -> np.ndarray:
        """Label image computed from vertex positions (no OpenGL)."""
        uv, depth = self.project(self.data.flexvert_xpos)
        facing = self.renderer.facing_camera(self.data)
        tri_labels = np.where(facing, self._front_label, self._back_label)
        return rasterize(uv, depth, self.spec_.elements, tri_labels, size)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.renderer.render(self.data, self.render_size)

    def close(self):
        self.renderer.close()

    # ----------------------------------------------------------------- human interface
    def render_grid(self) -> np.ndarray:
        """The current scene at ``render_size`` with the pick points (numbered circles) and
        drop points (numbered squares) drawn, for a person choosing an action."""
        img = self.renderer.render(self.data, self.render_size)
        return draw_points(img, self.pick_points(), self.drop_points())
