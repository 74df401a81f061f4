"""n-DOF planar reacher drawn as an 84x84 grey image (paper section 5.1, Table 1).

numpy only: no torch, no dpnlab import (``dpnlab`` imports ``tasks``, never the reverse).

The MDP
-------
* An arm of ``n_dof`` links, each of length ``1/n_dof``, with its base at (0, 0). The state
  is the vector of *relative* joint angles; the absolute angle of link k is the direction of
  the zero pose plus the sum of the first k joint angles. All angles start at 0, so the arm
  starts stretched along the zero pose: ``zero_pose="+y"`` (default) puts the end effector
  at (0, 1), ``"+x"`` at (1, 0).
* Why the zero pose is a parameter: the paper fixes the angles (0) and the base, not the
  direction the stretched arm points. Along +x the tip starts 0.317 from the target and
  every single move lowers the reward (doing nothing scores -0.317 per step, random play
  -0.42): a learner's best short-term bet is to stand still, and every learner here did.
  Along +y the tip starts 1.683 away and turning the base joint pays at once, which gives
  the learning curves of the paper's Fig. 5 something to show (measured: docs/tasks.md).
* ``Discrete(5 * n_dof)`` actions: action ``a`` moves joint ``a // 5`` by
  ``DELTAS[a % 5]`` radians; no other joint moves (see :func:`split_action`,
  :func:`action_index`).
* Reward after the move: ``-(|x - TARGET_X| + |y - TARGET_Y|)`` of the end effector.
* Never terminates; episodes end by truncation (``gymnasium.make(..., max_episode_steps=T)``).
* Outcome (the info of ``reset`` and of every ``step``): ``info["distance"]`` is the L1
  tip-to-target distance ``|x - TARGET_X| + |y - TARGET_Y|`` (minus the reward), read at an
  episode's last step as its final distance; ``info["is_success"]`` (SB3's convention) is
  ``distance <= success_distance`` (default :data:`SUCCESS_DISTANCE` = 0.1, why: there).
* Observation: ``(obs_size, obs_size, 1)`` uint8 grey image. The world->pixel mapping is fixed:
  the image centre is the base and the whole reachable disc (radius 1) fits with a margin.
  The arm is drawn at 255, the target as a small cross at 128, everything else is 0.

The drawing is :class:`dpnlab_tasks.raster.Raster` (a few tens of microseconds a step even at
n_dof = 50).
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .raster import Raster

#: Joint increments in radians, indexed by ``a % 5``.
DELTAS: tuple[float, ...] = (-0.0875, -0.0175, 0.0, 0.0175, 0.0875)
N_DELTAS: int = len(DELTAS)
#: Target position of the end effector (paper section 5.1).
TARGET_X: float = 0.6830
TARGET_Y: float = 0.0
TARGET: tuple[float, float] = (TARGET_X, TARGET_Y)

#: Default tolerance of ``info["is_success"]``: the tip within this L1 distance of the target.
#: 0.1 is a tenth of the arm's reach, 4 observation pixels (at 84 px, radius 1 is 39.5 px)
#: and twice the half-arm of the drawn target cross (2 px, 0.05): "on the target" as the
#: image shows it. It is well below the stretched starts (1.683 from +y,
#: 0.317 from +x), so neither start nor doing nothing counts. Measured from +y over T = 30
#: (final distance): the one-step greedy policy ends at 0.091 (n_dof 5-15) and succeeds; the
#: scripted expert, still folding, ends at 0.26-0.32 and a learned greedy DDPN episode
#: (a committed rollout strip, 5 DOF) at about 0.27, both short of it; random play ~1.3-1.7.
SUCCESS_DISTANCE: float = 0.1

#: Height error beyond which the scripted expert turns the base back (world units).
EXPERT_Y_TOL: float = 0.05

#: Grey levels of the observation.
ARM_LEVEL: int = 255
TARGET_LEVEL: int = 128

_DELTAS_ARR = np.asarray(DELTAS, dtype=np.float64)


# --------------------------------------------------------------------------------------
# action helpers
# --------------------------------------------------------------------------------------
def split_action(a: int) -> tuple[int, float]:
    """Action index -> ``(joint, delta)``: joint ``a // 5`` moves by ``DELTAS[a % 5]`` rad."""
    a = int(a)
    if a < 0:
        raise ValueError(f"action: must be >= 0, got {a}")
    return a // N_DELTAS, DELTAS[a % N_DELTAS]


def action_index(joint: int, k: int) -> int:
    """``(joint, k)`` -> action index, ``k`` being the index into :data:`DELTAS` (0..4)."""
    joint, k = int(joint), int(k)
    if joint < 0:
        raise ValueError(f"joint: must be >= 0, got {joint}")
    if not 0 <= k < N_DELTAS:
        raise ValueError(f"k: must be in 0..{N_DELTAS - 1}, got {k}")
    return joint * N_DELTAS + k


def action_meaning(a: int) -> str:
    """Human-readable description of action ``a``, e.g. ``"joint 3: +0.0175 rad"``."""
    joint, delta = split_action(a)
    return f"joint {joint}: {delta:+.4f} rad"


# --------------------------------------------------------------------------------------
# kinematics and reward
# --------------------------------------------------------------------------------------
#: Direction (absolute angle, rad) of the stretched zero pose, by ``zero_pose`` name.
ZERO_POSES: dict[str, float] = {"+x": 0.0, "+y": math.pi / 2, "-x": math.pi, "-y": -math.pi / 2}


def forward_kinematics(angles: np.ndarray, base: float = 0.0) -> np.ndarray:
    """Relative joint angles (n,) -> joint positions (n+1, 2), row 0 the base (0, 0),
    row n the end effector; links of length 1/n; ``base`` is the zero pose's direction."""
    angles = np.asarray(angles, dtype=np.float64)
    n = angles.shape[0]
    phi = base + np.cumsum(angles)
    pts = np.zeros((n + 1, 2))
    pts[1:, 0] = np.cumsum(np.cos(phi)) / n
    pts[1:, 1] = np.cumsum(np.sin(phi)) / n
    return pts


def reward_of(ee) -> float:
    """Reward of an end-effector position: ``-(|x - TARGET_X| + |y - TARGET_Y|)``."""
    return -(abs(float(ee[0]) - TARGET_X) + abs(float(ee[1]) - TARGET_Y))


def fold_goal(n_dof: int, base: float = 0.0) -> np.ndarray:
    """Joint angles that put the end effector exactly on the target by one fold.

    The arm is split at joint ``m = n_dof // 2`` into segments of lengths a = m/n and
    b = 1 - a; the fold angle θ solves a² + b² + 2ab·cos θ = |target|², and the base angle
    turns the folded arm back onto the target's bearing. All zeros for n_dof = 1 (the
    target at distance 0.683 < 1 is then out of reach).
    """
    g = np.zeros(n_dof)
    if n_dof < 2:
        return g
    m = n_dof // 2
    a = m / n_dof
    b = 1.0 - a
    r2 = TARGET_X**2 + TARGET_Y**2
    theta = math.acos(max(-1.0, min(1.0, (r2 - a * a - b * b) / (2 * a * b))))
    g[0] = math.atan2(TARGET_Y, TARGET_X) - math.atan2(b * math.sin(theta), a + b * math.cos(theta)) - base
    g[m] += theta
    return g


# --------------------------------------------------------------------------------------
# environment
# --------------------------------------------------------------------------------------
def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < low:
        raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
    return int(value)


class ReacherEnv(gym.Env):
    """n-DOF planar reacher with an image observation (see the module docstring).

    Parameters
    ----------
    n_dof: number of links / joints (>= 1); 5*n_dof discrete actions.
    render_mode: None, ``"rgb_array"`` (:meth:`render` returns an RGB picture at ``render_size``)
        or ``"human"`` (the picture in a matplotlib window, redrawn after every reset and step,
        at most ``render_fps`` frames a second; needs a GUI backend of matplotlib, and with a
        non-interactive one such as Agg it draws off-screen without error).
    obs_size: side of the square grey observation in pixels (>= 16).
    render_size: side of the RGB picture in pixels (>= 16).
    line_width: arm thickness in observation pixels (> 0); scaled for the RGB picture.
    demo_expert_prob: probability that :meth:`demo_action` takes the scripted expert's
        action (otherwise a uniformly random one).
    zero_pose: direction the arm points with all angles 0: ``"+y"`` (default), ``"+x"``,
        ``"-x"`` or ``"-y"`` (see the module docstring for why it matters).
    success_distance: tolerance (> 0, world units, L1 like the reward) of
        ``info["is_success"]``: the tip within it of the target; default 0.1
        (:data:`SUCCESS_DISTANCE` says why).

    Info of ``reset`` and ``step``: ``ee`` (tip position), ``distance`` (L1 tip-to-target
    distance, = -reward), ``is_success`` (``distance <= success_distance``).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 30}

    def __init__(
        self,
        n_dof: int = 5,
        render_mode: str | None = None,
        obs_size: int = 84,
        render_size: int = 336,
        line_width: float = 2.0,
        demo_expert_prob: float = 0.5,
        zero_pose: str = "+y",
        success_distance: float = SUCCESS_DISTANCE,
    ):
        super().__init__()
        self.n_dof = _check_int("n_dof", n_dof, 1)
        self.obs_size = _check_int("obs_size", obs_size, 16)
        self.render_size = _check_int("render_size", render_size, 16)
        if isinstance(line_width, bool) or not isinstance(line_width, Real) or not line_width > 0:
            raise ValueError(f"line_width: must be a number > 0, got {line_width!r}")
        if line_width > self.obs_size / 8:
            raise ValueError(f"line_width: must be <= obs_size/8 = {self.obs_size / 8}, got {line_width!r}")
        self.line_width = float(line_width)
        if (
            isinstance(demo_expert_prob, bool)
            or not isinstance(demo_expert_prob, Real)
            or not 0.0 <= demo_expert_prob <= 1.0
        ):
            raise ValueError(f"demo_expert_prob: must be a number in [0, 1], got {demo_expert_prob!r}")
        self.demo_expert_prob = float(demo_expert_prob)
        if zero_pose not in ZERO_POSES:
            raise ValueError(f"zero_pose: must be one of {', '.join(ZERO_POSES)}, got {zero_pose!r}")
        self.zero_pose, self.base_angle = zero_pose, ZERO_POSES[zero_pose]
        if (
            isinstance(success_distance, bool)
            or not isinstance(success_distance, Real)
            or not math.isfinite(success_distance)
            or not success_distance > 0
        ):
            raise ValueError(f"success_distance: must be a finite number > 0, got {success_distance!r}")
        self.success_distance = float(success_distance)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.render_mode = render_mode

        self.action_space = spaces.Discrete(N_DELTAS * self.n_dof)
        self.observation_space = spaces.Box(0, 255, (self.obs_size, self.obs_size, 1), np.uint8)

        self._raster = Raster(self.obs_size, self.n_dof, self.line_width)
        self._bg = np.zeros(self.obs_size * self.obs_size, dtype=np.uint8)
        self._bg[self._raster.cross_indices(TARGET, max(1, round(self.obs_size / 42)))] = TARGET_LEVEL
        self._big: Raster | None = None  # RGB rasteriser, built on first render()
        self._window = None  # (figure, image) of render_mode="human"

        self._fold_joint = self.n_dof // 2
        self.fold_goal = fold_goal(self.n_dof, self.base_angle)
        self.angles = np.zeros(self.n_dof)
        self._joints = forward_kinematics(self.angles, self.base_angle)

    # ---- state --------------------------------------------------------------------------
    @property
    def joints(self) -> np.ndarray:
        """Joint positions (n+1, 2), base first, end effector last (a copy)."""
        return self._joints.copy()

    @property
    def ee(self) -> tuple[float, float]:
        """End-effector position (x, y)."""
        return float(self._joints[-1, 0]), float(self._joints[-1, 1])

    def world_to_pixel(self, xy) -> tuple[int, int]:
        """World point (x, y) -> (row, col) of the observation pixel it is drawn at."""
        return self._raster.pixel_index(xy)

    def _info(self) -> dict:
        x, y = self.ee
        distance = abs(x - TARGET_X) + abs(y - TARGET_Y)
        return {"ee": (x, y), "distance": distance, "is_success": bool(distance <= self.success_distance)}

    def _obs(self) -> np.ndarray:
        img = self._bg.copy()
        img[self._raster.chain_indices(self._joints)] = ARM_LEVEL
        return img.reshape(self.obs_size, self.obs_size, 1)

    # ---- gymnasium API ----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Back to the start state (all angles 0). ``options={"angles": seq}`` starts from
        the given relative joint angles instead (tests, diagnostics)."""
        super().reset(seed=seed)
        angles = None if options is None else options.get("angles")
        if angles is None:
            self.angles = np.zeros(self.n_dof)
        else:
            angles = np.asarray(angles, dtype=np.float64).reshape(-1)
            if angles.shape != (self.n_dof,):
                raise ValueError(f"options.angles: must have {self.n_dof} values, got {angles.shape[0]}")
            self.angles = angles.copy()
        self._joints = forward_kinematics(self.angles, self.base_angle)
        if self.render_mode == "human":
            self.render()
        return self._obs(), self._info()

    def step(self, action):
        a = int(action)
        if not 0 <= a < self.action_space.n:
            raise ValueError(f"action: must be in 0..{self.action_space.n - 1}, got {a}")
        joint, delta = a // N_DELTAS, DELTAS[a % N_DELTAS]
        self.angles[joint] += delta
        self._joints = forward_kinematics(self.angles, self.base_angle)
        x, y = self._joints[-1]
        reward = -(abs(x - TARGET_X) + abs(y - TARGET_Y))
        if self.render_mode == "human":
            self.render()
        return self._obs(), float(reward), False, False, self._info()

    def render(self):
        """``rgb_array``: (render_size, render_size, 3) uint8 picture — white background,
        dark-blue arm, red target cross, grey base; None when render_mode is None."""
        if self.render_mode is None:
            return None
        if self.render_mode == "human":
            self._show(self._picture())
            return None
        return self._picture()

    def _show(self, img: np.ndarray) -> None:
        """Draw ``img`` in this env's matplotlib window (created on first use; matplotlib is
        imported only here, so the env itself needs numpy only)."""
        import matplotlib.pyplot as plt

        if self._window is None or not plt.fignum_exists(self._window[0].number):
            fig, ax = plt.subplots(figsize=(4, 4), num=f"dpnlab Reacher ({self.n_dof} DOF)")
            ax.set_axis_off()
            self._window = (fig, ax.imshow(img))
            plt.show(block=False)
        else:
            self._window[1].set_data(img)
        self._window[0].canvas.draw_idle()
        plt.pause(1.0 / self.metadata["render_fps"])

    def close(self):
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
            self._window = None

    def _picture(self) -> np.ndarray:
        """The (render_size, render_size, 3) uint8 picture of the current state."""
        s = self.render_size
        if self._big is None:
            self._big = Raster(s, self.n_dof, self.line_width * s / self.obs_size)
        img = np.full((s * s, 3), 255, dtype=np.uint8)
        img[self._big.cross_indices(TARGET, max(2, round(s / 42)))] = (220, 30, 30)
        img[self._big.chain_indices(self._joints)] = (30, 50, 140)
        base = self._big.cross_indices((0.0, 0.0), max(1, round(s / 84)))
        img[base] = (120, 120, 120)
        return img.reshape(s, s, 3)

    # ---- helpers ------------------------------------------------------------------------
    def split_action(self, a: int) -> tuple[int, float]:
        """Action index -> ``(joint, delta)`` (validated against this env's action count)."""
        if not 0 <= int(a) < self.action_space.n:
            raise ValueError(f"action: must be in 0..{self.action_space.n - 1}, got {a}")
        return split_action(a)

    def action_index(self, joint: int, k: int) -> int:
        """``(joint, k)`` -> action index, ``k`` indexing :data:`DELTAS`."""
        if not 0 <= int(joint) < self.n_dof:
            raise ValueError(f"joint: must be in 0..{self.n_dof - 1}, got {joint}")
        return action_index(joint, k)

    def action_meaning(self, a: int) -> str:
        """Human-readable description of action ``a``."""
        self.split_action(a)
        return action_meaning(a)

    def lookahead_rewards(self) -> np.ndarray:
        """Reward every action would give from the current state, shape (5n,).

        Moving joint j by d rotates the end effector about joint j:
        ``ee' = p_j + R(d) (ee - p_j)``; computed for all (j, d) at once.
        """
        p = self._joints[:-1]  # (n, 2) position of joint j
        rel = self._joints[-1] - p  # (n, 2)
        c, s = np.cos(_DELTAS_ARR), np.sin(_DELTAS_ARR)  # (5,)
        x = p[:, :1] + c * rel[:, :1] - s * rel[:, 1:]
        y = p[:, 1:] + s * rel[:, :1] + c * rel[:, 1:]
        return (-(np.abs(x - TARGET_X) + np.abs(y - TARGET_Y))).ravel()

    def greedy_action(self) -> int:
        """Best action by one-step lookahead on the reward (ties: lowest index).

        From the stretched start it stays put (every single move increases the L1 distance
        to first order), so it scores exactly the do-nothing reward, -0.317 per step.
        """
        return int(np.argmax(self.lookahead_rewards()))

    def expert_action(self) -> int:
        """A good scripted policy (the reference the demonstrator is worse than).

        Folds the arm at joint ``n // 2`` towards the two-segment inverse-kinematics
        solution that puts the end effector on the target (:attr:`fold_goal`), moving the
        fold joint by the largest step and rotating the base joint whenever the end
        effector's height drifts beyond ``EXPERT_Y_TOL``; once the fold is done (or for
        n_dof = 1, where the target is out of reach) it takes the greedy action.
        """
        if self.n_dof < 2:
            return self.greedy_action()
        m = self._fold_joint
        remaining = self.fold_goal[m] - self.angles[m]
        if remaining < 0.5 * DELTAS[3]:
            return self.greedy_action()
        if abs(self._joints[-1, 1] - TARGET_Y) > EXPERT_Y_TOL:
            return int(np.argmax(self.lookahead_rewards()[:N_DELTAS]))  # base joint only
        k = 4 if remaining >= DELTAS[4] - 0.5 * DELTAS[3] else 3
        return action_index(m, k)

    def demo_action(self, rng: np.random.Generator) -> int:
        """Scripted *non-expert* demonstrator: with probability ``demo_expert_prob`` the
        :meth:`expert_action`, otherwise a uniformly random action (rng draws: one
        uniform, plus one integer when random)."""
        if rng.random() < self.demo_expert_prob:
            return self.expert_action()
        return int(rng.integers(self.action_space.n))
