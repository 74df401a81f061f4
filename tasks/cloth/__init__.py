"""MuJoCo cloth tasks: handkerchief flipping and t-shirt folding (see handkerchief.py,
tshirt.py). Importing this package first selects a headless OpenGL backend for MuJoCo
(:mod:`tasks.cloth.gl`), which must happen before ``mujoco`` is imported."""

from .gl import GL_BACKEND  # noqa: F401
