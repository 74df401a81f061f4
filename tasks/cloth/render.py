"""Headless OpenGL selection and the per-environment renderer.

MuJoCo picks its OpenGL platform from ``MUJOCO_GL`` when ``mujoco`` is *imported*, so this
module must be imported before ``mujoco`` anywhere in ``tasks.cloth`` (every module that
imports mujoco imports this one first). :func:`select_gl_backend`

* respects a ``MUJOCO_GL`` the user has set;
* otherwise probes EGL (Mesa llvmpipe works without a GPU or a display) with ``ctypes``,
  without importing mujoco, and falls back to OSMesa;
* if neither works, the first render raises :class:`GLBackendError` naming the Debian
  packages to install (see ``.ci/apt-packages.txt``).

:class:`ClothRenderer` owns one ``mujoco.Renderer`` per image size and reuses it (creating
one costs 100-400 ms), hides the gripper (geom group 5) and applies two-sided colouring:
before each render every cloth triangle gets its front or back material depending on which
side faces the camera.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

logger = logging.getLogger(__name__)

APT_HINT = (
    "install Mesa's offscreen OpenGL: `apt-get install -y libegl1 libegl-mesa0 libgl1 "
    "libgl1-mesa-dri` (EGL, preferred) or `apt-get install -y libosmesa6` (OSMesa), or set "
    "MUJOCO_GL to a backend that works here"
)


class GLBackendError(RuntimeError):
    """No usable headless OpenGL backend."""


def _egl_works() -> bool:
    """Can EGL initialise a display here? Probed with ctypes, as mujoco would use it."""
    try:
        name = ctypes.util.find_library("EGL") or "libEGL.so.1"
        egl = ctypes.CDLL(name)
    except OSError:
        return False
    try:
        egl.eglGetDisplay.restype = ctypes.c_void_p
        egl.eglGetDisplay.argtypes = [ctypes.c_void_p]
        egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        egl.eglTerminate.argtypes = [ctypes.c_void_p]
        # EGL_PLATFORM_SURFACELESS_MESA needs no display server; try it first, then default
        disp = None
        try:
            get_platform = egl.eglGetPlatformDisplayEXT
        except AttributeError:
            get_platform = None
        if get_platform is None:
            try:
                egl.eglGetProcAddress.restype = ctypes.c_void_p
                egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
                addr = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
                if addr:
                    get_platform = ctypes.CFUNCTYPE(
                        ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p
                    )(addr)
            except AttributeError:
                get_platform = None
        if get_platform is not None:
            get_platform.restype = ctypes.c_void_p
            disp = get_platform(0x31DD, None, None)  # EGL_PLATFORM_SURFACELESS_MESA
        if not disp:
            disp = egl.eglGetDisplay(None)
        if not disp:
            return False
        major, minor = ctypes.c_int(), ctypes.c_int()
        ok = egl.eglInitialize(disp, ctypes.byref(major), ctypes.byref(minor))
        if ok:
            egl.eglTerminate(disp)
        return bool(ok)
    except Exception:  # noqa: BLE001 - any failure means "not usable"
        return False


def _osmesa_works() -> bool:
    try:
        ctypes.CDLL(ctypes.util.find_library("OSMesa") or "libOSMesa.so.8")
        return True
    except OSError:
        return False


def select_gl_backend() -> str:
    """Set ``MUJOCO_GL`` if the user has not; return the choice.

    Returns ``""`` when nothing works; rendering then raises :class:`GLBackendError`.
    """
    chosen = os.environ.get("MUJOCO_GL", "")
    if chosen:
        return chosen
    late = "mujoco" in sys.modules
    for name, probe in (("egl", _egl_works), ("osmesa", _osmesa_works)):
        if probe():
            os.environ["MUJOCO_GL"] = name
            if late:
                _swap_gl_context(name)
            return name
    logger.warning("no headless OpenGL backend found: %s", APT_HINT)
    return ""


def _swap_gl_context(name: str) -> None:
    """mujoco was imported before ``MUJOCO_GL`` was set, so it chose its default (GLFW,
    which needs a display). Point its renderer at the headless backend instead; this works
    as long as PyOpenGL has not been initialised for another platform yet."""
    try:
        import importlib

        gl_context = importlib.import_module("mujoco.rendering.classic.gl_context")
        backend = importlib.import_module(f"mujoco.{name}")
        gl_context.GLContext = backend.GLContext
        logger.info("mujoco was imported before MUJOCO_GL was set; switched it to %s", name)
    except Exception as exc:  # noqa: BLE001
        logger.warning(
            "mujoco was imported before tasks.cloth chose MUJOCO_GL=%s and could not be "
            "switched (%s); set MUJOCO_GL=%s in the environment before starting Python",
            name, exc, name,
        )


GL_BACKEND = select_gl_backend()

import mujoco  # noqa: E402  (must come after select_gl_backend)
import numpy as np  # noqa: E402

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
            except Exception:  # noqa: BLE001 - closing at interpreter exit may fail harmlessly
                pass
        self._renderers.clear()
