import aed_rl  # noqa: F401  (chooses the headless MuJoCo backend before TorchRL's envs import mujoco)
