"""Headless OpenGL selection for the cloth renderer (each case in a fresh interpreter,
because MuJoCo fixes its backend when it is imported)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

RENDER = (
    "from dpnlab_tasks.cloth.handkerchief import HandkerchiefEnv\n"
    "import os\n"
    "env = HandkerchiefEnv(); obs, _ = env.reset(seed=0)\n"
    "print(os.environ.get('MUJOCO_GL'), obs.shape, int(obs.std() > 5))\n"
    "env.close()\n"
)


def run(code: str, **env_overrides) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update(env_overrides)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=120)


def test_picks_a_headless_backend_when_unset():
    out = run(RENDER)
    assert out.returncode == 0, out.stderr
    gl, *_rest = out.stdout.split()
    assert gl in ("egl", "osmesa")
    assert out.stdout.strip().endswith("(84, 84, 3) 1")


def test_respects_the_users_choice():
    out = run("import dpnlab_tasks.cloth.render as r; print(r.GL_BACKEND)", MUJOCO_GL="osmesa")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "osmesa"


def test_works_when_mujoco_was_imported_first():
    out = run("import mujoco\n" + RENDER)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("(84, 84, 3) 1")


def test_failure_names_the_packages(monkeypatch):
    import mujoco
    from dpnlab_tasks.cloth import gl, render
    from dpnlab_tasks.cloth.scene import handkerchief_scene

    def broken(*a, **k):
        raise mujoco.FatalError("gladLoadGL error")

    monkeypatch.setattr(render.mujoco, "Renderer", broken)
    spec = handkerchief_scene()
    model = mujoco.MjModel.from_xml_string(spec.xml)
    zeros = [0] * len(spec.elements)
    r = render.ClothRenderer(model, spec.elements, zeros, zeros)
    with pytest.raises(gl.GLBackendError, match="apt-get install"):
        r.render(mujoco.MjData(model), 84)
