"""Tiny trained checkpoints for the analysis tests (trained once per session, a few seconds each)."""
import aed_rl  # noqa: F401  (chooses the headless MuJoCo backend before TorchRL's envs import mujoco)
import pytest

from aed_rl.data import write_synthetic_dataset
from aed_rl.trainers import train
from tests.tiny_runs import make_tiny_config


def _train(root, dataset, **changes):
    cfg = make_tiny_config(root, "logger=none", "vae.steps=2", "optim.steps=3", dataset=str(dataset),
                           run_dir=str(root), **changes)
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
