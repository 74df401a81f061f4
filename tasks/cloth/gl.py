"""Headless OpenGL selection, done when ``tasks.cloth`` is first imported.

MuJoCo picks its OpenGL platform from ``MUJOCO_GL`` when ``mujoco`` is *imported*, so this
runs from ``tasks/cloth/__init__.py``, before any cloth module imports mujoco.
:func:`select_gl_backend`

* respects a ``MUJOCO_GL`` the user has set;
* otherwise probes EGL (Mesa llvmpipe works without a GPU or a display) with ``ctypes``,
  without importing mujoco, and falls back to OSMesa;
* if mujoco had already been imported without ``MUJOCO_GL`` (it then chose GLFW, which
  needs a display), it points mujoco's renderer at the headless backend found;
* if nothing works, the first render raises :class:`GLBackendError` naming the Debian
  packages to install (see ``.ci/apt-packages.txt``).

This module imports nothing from mujoco unless mujoco is already loaded.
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
