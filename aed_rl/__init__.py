"""aed_rl: the Action Experience Dictionary for World Action Models, on TorchRL."""
import os as _os
import sys as _sys

__version__ = "0.1.0"

# MuJoCo fixes its OpenGL backend when first imported, and TorchRL imports it
# with its envs (even `torchrl.data.vla` does). Without a display, choose
# headless EGL before that happens; `aed_rl.collectors.rendering` checks the
# choice and explains what to install when rendering fails.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY") and "mujoco" not in _sys.modules:
    _os.environ["MUJOCO_GL"] = "egl"
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
