import aed_rl  # noqa: F401  (chooses the headless MuJoCo backend before TorchRL's envs import mujoco)
import functools

import pytest

from aed_rl.data import write_synthetic_dataset
from aed_rl.trainers import FeatureConfig, OptimConfig, TrainConfig, VAEConfig


def make_tiny_config(root, **changes) -> TrainConfig:
    """A tiny-preset run over a synthetic Meta-World-shaped dataset (4-D actions, 7-D state, 16 px)."""
    cfg = TrainConfig(
        dataset=str(root / "ds"), run_dir=str(root / "run"), preset="tiny",
        vae=VAEConfig(latent_channels=8, width=16, stages=2, steps=4, batch_size=8),
        features=FeatureConfig(target_dim=8, target_stages=2, text_dim=16),
        optim=OptimConfig(steps=6, batch_size=4), log_every=2, progress=False, threads=1,
    )
    return cfg.replace(**changes)


@pytest.fixture
def tiny_config(tmp_path):
    """``make_tiny_config`` rooted at ``tmp_path`` (a fixture: spawned DDP workers cannot import conftest)."""
    return functools.partial(make_tiny_config, tmp_path)


@pytest.fixture
def tiny_dataset(tmp_path):
    return write_synthetic_dataset(tmp_path / "ds", lengths=(30, 25, 40, 20))
