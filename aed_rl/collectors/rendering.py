"""Choose a MuJoCo OpenGL backend that works on this machine.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported, so the
choice has to happen before any env module imports it. On a machine without a
GPU the working backends are Mesa's EGL (``libegl1 libegl-mesa0
libgl1-mesa-dri``) and OSMesa (``libosmesa6``); ``run.sh`` installs both.

Each candidate is tried in a fresh interpreter (a failed GL initialisation can
leave the current process unusable); the answer is cached in ``MUJOCO_GL``
so child processes inherit it.
"""
from __future__ import annotations

import os
import subprocess
import sys

__all__ = ["RenderingUnavailableError", "select_mujoco_gl", "rendering_unavailable", "CANDIDATE_BACKENDS"]

CANDIDATE_BACKENDS = ("egl", "osmesa")

_PROBE = (
    "import mujoco, numpy as np\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos=\"0 0 1\"/>"
    "<geom type=\"sphere\" size=\".1\" rgba=\"1 0 0 1\"/></worldbody></mujoco>')\n"
    "d = mujoco.MjData(m)\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "mujoco.mj_forward(m, d)\n"
    "r.update_scene(d)\n"
    "assert r.render().any(), 'rendered a black frame'\n"
)

_HELP = (
    "No MuJoCo rendering backend works here (tried MUJOCO_GL={tried}).\n"
    "Install Mesa's EGL or OSMesa, e.g. on Debian/Ubuntu:\n"
    "    apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6\n"
    "(./run.sh does this), or set MUJOCO_GL to a backend that works on this "
    "machine (egl, osmesa, or glfw with a display).\nLast error:\n{error}"
)


class RenderingUnavailableError(RuntimeError):
    """No OpenGL backend can render MuJoCo scenes in this environment."""


def rendering_unavailable(error: BaseException | str) -> RenderingUnavailableError:
    """The error to raise when creating a renderer with the current ``MUJOCO_GL`` failed."""
    return RenderingUnavailableError(_HELP.format(tried=os.environ.get("MUJOCO_GL", "(unset)"), error=error))


def _probe(backend: str) -> str | None:
    """``None`` if ``backend`` renders a non-black frame, else the error text."""
    env = dict(os.environ, MUJOCO_GL=backend)
    if backend in CANDIDATE_BACKENDS:
        env["PYOPENGL_PLATFORM"] = backend
    try:
        out = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60
        )
    except subprocess.TimeoutExpired:
        return f"{backend}: probe timed out"
    if out.returncode == 0:
        return None
    return f"{backend}: " + (out.stderr.strip().splitlines() or ["failed"])[-1]


def select_mujoco_gl(candidates: tuple[str, ...] = CANDIDATE_BACKENDS) -> str:
    """Set and return a working ``MUJOCO_GL``.

    An explicit ``MUJOCO_GL`` in the environment is respected (and checked);
    otherwise the ``candidates`` are tried in order.

    Raises:
        RenderingUnavailableError: when no backend renders; the message says
            what to install and which variable to set.
    """
    if "mujoco" in sys.modules and os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]  # too late to change it anyway
    requested = os.environ.get("MUJOCO_GL")
    tried = (requested,) if requested else tuple(candidates)
    errors = []
    for backend in tried:
        error = _probe(backend)
        if error is None:
            os.environ["MUJOCO_GL"] = backend
            if backend in CANDIDATE_BACKENDS:
                os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
        errors.append(error)
    raise RenderingUnavailableError(_HELP.format(tried="/".join(tried), error="\n".join(errors)))
