"""Tiny trained checkpoints for the analysis tests (trained once per session, a few seconds each)."""
import aed_rl  # noqa: F401  (chooses the headless MuJoCo backend before TorchRL's envs import mujoco)
import pytest

from aed_rl.data import write_synthetic_dataset
from aed_rl.trainers import FeatureConfig, OptimConfig, TrainConfig, VAEConfig, train


def _train(root, dataset, **changes):
    cfg = TrainConfig(
        dataset=str(dataset), run_dir=str(root), preset="tiny", logger="none", progress=False, threads=1,
        vae=VAEConfig(latent_channels=8, width=16, stages=2, steps=2, batch_size=8),
        features=FeatureConfig(target_dim=8, target_stages=2, text_dim=16),
        optim=OptimConfig(steps=3, batch_size=4), **changes,
    )
    return train(cfg).checkpoint


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    """``{"dataset": dir, "full": checkpoint, "-MT": checkpoint}`` over a synthetic two-task dataset."""
    root = tmp_path_factory.mktemp("analysis_runs")
    dataset = write_synthetic_dataset(root / "ds", lengths=(30, 25, 40, 20)).path
    return {"dataset": dataset, "full": _train(root / "full", dataset),
            "-MT": _train(root / "no_mt", dataset, ablation="-MT")}


@pytest.fixture
def train_run():
    """``train_run(root, dataset, **changes)``: a tiny checkpoint of another configuration (one test's own)."""
    return _train
