"""The pick-and-drop primitive shared by both cloth tasks.

A real robot's gripper pinches the cloth at one point, lifts it, carries it, lowers it and
lets go. Here the gripper is a mocap body and the pinch is one ``connect`` equality between
the gripper and the grasped vertex's body: per action the equality is retargeted
(``eq_obj2id``) to the *top-layer* vertex nearest the pick point and switched on, the mocap
body is moved along a smooth path (lift, carry, lower), the equality is switched off
(release) and the simulation runs on until the cloth is at rest or a time limit is reached
(settle).

"Top layer": among the vertices whose horizontal distance to the pick point is within
``grasp_tolerance`` of the nearest one, the highest is grasped, as a gripper coming from
above would pinch the uppermost layer of a folded cloth.

Settling ends when every vertex velocity component is below ``settle_velocity`` (checked
every 5 steps) or after ``settle_steps``. With the environments' defaults (0.05 m/s, 25
steps) it is nearly always the limit that ends it, and not because of contact jitter alone:
measured over random actions, 0.25 s after the release the cloth is still slumping (folds
settling: over the next 0.55 s vertices move 3-12 mm on average, up to 5 cm; the 95th
percentile vertex speed is still ~0.1 m/s). Jitter-tolerant criteria (95th/90th percentile
speed below 0.1 m/s, largest 5-step displacement below 0.1-0.2 m/s x 5 dt) or a threshold of
0.2-0.3 m/s end it only 0.2-3.5 steps earlier on average (of ~56 per action), and a
shorter limit leaves visibly more motion after the observation, so the limit stays the
effective rule. :class:`PrimitiveResult` reports the settle steps and whether the criterion
ended them (``bench/bench_cloth.py`` prints both).

Stability is checked on the way (NaN, vertices flying off, MuJoCo warnings); an unstable
simulation is reported back, never raised, so the environment can truncate the episode.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import mujoco
import numpy as np

#: MuJoCo warnings that mean the simulation can no longer be trusted (all but the
#: informational ones); their counters are cleared by ``mj_resetData`` at every reset.
_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_INERTIA,
    mujoco.mjtWarning.mjWARN_CONTACTFULL,
    mujoco.mjtWarning.mjWARN_CNSTRFULL,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL,
)


@dataclass(frozen=True)
class PrimitiveParams:
    """Timing and geometry of one pick-and-drop (metres, seconds, simulation steps)."""

    lift_height: float = 0.08  # gripper height above the table while carrying
    release_height: float = 0.02  # gripper height at which the cloth is let go
    speed: float = 0.8  # gripper speed along the path, m/s
    min_phase_steps: int = 4  # at least this many steps per phase (lift, carry, lower)
    settle_steps: int = 80  # time limit of the settle phase
    settle_velocity: float = 0.03  # settled when every vertex is slower than this, m/s
    grasp_tolerance: float = 0.012  # top-layer search radius beyond the nearest vertex, m
    max_extent: float = 2.0  # a vertex farther than this from the origin: unstable, m


@dataclass
class PrimitiveResult:
    grasped_vertex: int
    steps: int
    unstable: bool
    reason: str = ""
    settle_steps: int = 0  # steps run after the release
    settled: bool = False  # the settle phase ended by the velocity criterion, not the limit


def _smooth(n: int) -> np.ndarray:
    """``n`` interpolation weights in (0, 1], eased at both ends (no velocity jumps)."""
    s = np.arange(1, n + 1) / n
    return 0.5 - 0.5 * np.cos(np.pi * s)


class PickAndDrop:
    """Bound to one model: knows the gripper, the grasp equality and the cloth's vertex bodies."""

    def __init__(self, model: mujoco.MjModel, params: PrimitiveParams | None = None):
        self.model = model
        self.params = params or PrimitiveParams()
        self.eq_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, "grasp")
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "gripper")
        self.mocap_id = int(model.body_mocapid[gid])
        self.vert_body = np.asarray(model.flex_vertbodyid[: model.flex_vertnum[0]], dtype=np.int64)
        self.park = np.array([0.0, 0.0, 0.5])

    # ------------------------------------------------------------------ helpers
    def top_vertex(self, data: mujoco.MjData, xy: np.ndarray) -> int:
        """The highest vertex among those (horizontally) nearest to ``xy``."""
        pos = data.flexvert_xpos[: len(self.vert_body)]
        dist = np.linalg.norm(pos[:, :2] - np.asarray(xy)[None, :2], axis=1)
        near = np.flatnonzero(dist <= dist.min() + self.params.grasp_tolerance)
        return int(near[np.argmax(pos[near, 2])])

    def stability_problem(self, data: mujoco.MjData) -> str:
        """Why the simulation is unusable, or ``""`` when it is fine."""
        if not (np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))):
            return "non-finite state"
        pos = data.flexvert_xpos
        if np.abs(pos).max() > self.params.max_extent:
            return "vertices far outside the scene"
        if pos[:, 2].min() < -0.05:
            return "cloth fell through the table"
        for w in _BAD_WARNINGS:
            if data.warning[int(w)].number > 0:
                return f"MuJoCo warning {w.name}"
        return ""

    def _step(self, data: mujoco.MjData, n_done: int) -> str:
        mujoco.mj_step(self.model, data)
        # checking every step is cheap next to the solver, but every 5th suffices
        if n_done % 5 == 0:
            return self.stability_problem(data)
        return ""

    # ------------------------------------------------------------------ the primitive
    def __call__(self, data: mujoco.MjData, pick_xy, drop_xy) -> PrimitiveResult:
        p = self.params
        m = self.model
        v = self.top_vertex(data, np.asarray(pick_xy, dtype=float))
        start = data.flexvert_xpos[v].copy()
        # retarget the connect equality: body2 = the vertex body, anchors at both origins
        m.eq_obj2id[self.eq_id] = self.vert_body[v]
        m.eq_data[self.eq_id, :6] = 0.0
        data.mocap_pos[self.mocap_id] = start
        data.eq_active[self.eq_id] = 1

        lift = np.array([start[0], start[1], p.lift_height])
        carry = np.array([drop_xy[0], drop_xy[1], p.lift_height])
        lower = np.array([drop_xy[0], drop_xy[1], p.release_height])
        waypoints = [start, lift, carry, lower]
        dt = m.opt.timestep
        n = 0
        problem = ""
        for a, b in itertools.pairwise(waypoints):
            k = max(p.min_phase_steps, int(np.ceil(np.linalg.norm(b - a) / (p.speed * dt))))
            for w in _smooth(k):
                data.mocap_pos[self.mocap_id] = a + w * (b - a)
                problem = self._step(data, n)
                n += 1
                if problem:
                    break
            if problem:
                break
        # release and settle
        data.eq_active[self.eq_id] = 0
        data.mocap_pos[self.mocap_id] = self.park
        n_settle, settled = 0, False
        if not problem:
            for i in range(p.settle_steps):
                problem = self._step(data, n)
                n += 1
                n_settle += 1
                if problem:
                    break
                if i % 5 == 4:
                    vel = np.abs(data.qvel).max()
                    if vel < p.settle_velocity:
                        settled = True
                        break
        if not problem:
            problem = self.stability_problem(data)
        return PrimitiveResult(grasped_vertex=v, steps=n, unstable=bool(problem), reason=problem,
                               settle_steps=n_settle, settled=settled)
