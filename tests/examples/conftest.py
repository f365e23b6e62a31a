# MuJoCo binds its OpenGL backend when first imported, and test modules import
# TorchRL's envs (which import mujoco) before aed_rl: import aed_rl first so it
# can choose a headless backend (see aed_rl/__init__.py).
import aed_rl  # noqa: F401
