"""The per-environment renderer (the OpenGL backend is chosen in :mod:`tasks.cloth.gl`).

:class:`ClothRenderer` owns one ``mujoco.Renderer`` per image size and reuses it (creating
one costs 100-400 ms), hides the gripper (geom group 5) and applies two-sided colouring:
before each render every cloth triangle gets its front or back material depending on which
side faces the camera.
"""

from __future__ import annotations

import logging
import os

import mujoco
import numpy as np

from .gl import APT_HINT, GL_BACKEND, GLBackendError

__all__ = ["APT_HINT", "GL_BACKEND", "ClothRenderer", "GLBackendError"]

logger = logging.getLogger(__name__)

GRIPPER_GROUP = 5


class ClothRenderer:
    """Top-camera renderer of one cloth model at two sizes (observation and human).

    ``front`` / ``back``: material id per flex element for the face that points up at rest
    and for the other face. ``elements``: (nelem, 3) vertex ids, counter-clockwise from +z at
    rest, so a triangle shows its front to the camera when its normal points at the camera.
    """

    def __init__(self, model: mujoco.MjModel, elements: np.ndarray, front: np.ndarray,
                 back: np.ndarray, camera: str = "top"):
        self.model = model
        self.elements = np.asarray(elements)
        self.front = np.asarray(front, dtype=model.flex_matid.dtype)
        self.back = np.asarray(back, dtype=model.flex_matid.dtype)
        self.camera = camera
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.option = mujoco.MjvOption()
        self.option.geomgroup[GRIPPER_GROUP] = 0

    def _renderer(self, size: int) -> mujoco.Renderer:
        key = (size, size)
        if key not in self._renderers:
            try:
                self._renderers[key] = mujoco.Renderer(self.model, size, size)
            except Exception as exc:  # mujoco raises various types for GL failures
                raise GLBackendError(
                    f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}"
                    f" ({exc}); {APT_HINT}"
                ) from exc
        return self._renderers[key]

    def facing_camera(self, data: mujoco.MjData) -> np.ndarray:
        """Per element: True when its front face points towards the camera."""
        p = data.flexvert_xpos
        e = self.elements
        normal = np.cross(p[e[:, 1]] - p[e[:, 0]], p[e[:, 2]] - p[e[:, 0]])
        cam = data.cam_xpos[self.cam_id]
        return np.einsum("ij,ij->i", normal, cam - p[e].mean(axis=1)) > 0

    def render(self, data: mujoco.MjData, size: int) -> np.ndarray:
        """RGB uint8 image (size, size, 3) from the top camera."""
        self.model.flex_matid[:] = np.where(self.facing_camera(data), self.front, self.back)
        r = self._renderer(size)
        r.update_scene(data, camera=self.camera, scene_option=self.option)
        return r.render().copy()

    def close(self) -> None:
        for r in self._renderers.values():
            try:
                r.close()
            except Exception as exc:  # noqa: BLE001 - closing at exit may fail harmlessly
                logger.debug("renderer close failed: %s", exc)
        self._renderers.clear()
