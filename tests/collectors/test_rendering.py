import subprocess
import sys

import pytest

from aed_rl.collectors.rendering import _probe


@pytest.mark.render
def test_a_cpu_backend_renders_here():
    # run.sh installs Mesa's EGL and OSMesa; at least one must draw a frame.
    errors = [_probe(backend) for backend in ("egl", "osmesa")]
    assert None in errors, errors


def test_unusable_backend_gives_an_actionable_error():
    code = (
        "import os; os.environ['MUJOCO_GL'] = 'no-such-backend'\n"
        "from aed_rl.collectors.rendering import select_mujoco_gl\n"
        "select_mujoco_gl()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode != 0
    assert "RenderingUnavailableError" in out.stderr
    assert "apt-get install" in out.stderr and "MUJOCO_GL" in out.stderr
