"""The tiny training run that the tests share: the tiny preset over a synthetic Meta-World-shaped dataset
(4-D actions, 7-D state, 16 px frames from two cameras), seconds on one core.

Importable as ``tests.tiny_runs`` (the repository root is on the path: pytest's ``pythonpath``, the DDP
workers' and the benchmarks' ``PYTHONPATH``); the fixtures of ``tests/conftest.py`` wrap it.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from aed_rl.data import DemonstrationDataset
from aed_rl.trainers import TrainConfig, load_config, make_window_sampler, prepare_stages

__all__ = ["TINY_OVERRIDES", "make_tiny_config", "training_parts"]

#: ``aed-rl train`` overrides of the tiny run (without ``dataset`` and ``run_dir``).
TINY_OVERRIDES = (
    "preset=tiny", "threads=1", "progress=false", "log_every=2",
    "vae.latent_channels=8", "vae.width=16", "vae.stages=2", "vae.steps=4", "vae.batch_size=8",
    "features.target_dim=8", "features.target_stages=2", "features.text_dim=16",
    "optim.steps=6", "optim.batch_size=4",
)


def make_tiny_config(root: str | Path, *overrides: str, **changes) -> TrainConfig:
    """The tiny run over ``<root>/ds`` into ``<root>/run``, then ``overrides`` (``"optim.steps=3"``, as on the
    command line; a later one wins) and ``changes`` (``TrainConfig`` fields, as ``TrainConfig.replace`` takes
    them)."""
    root = Path(root)
    cfg = load_config(TrainConfig, None, [*TINY_OVERRIDES, f"dataset={root / 'ds'}", f"run_dir={root / 'run'}",
                                          *overrides])
    return cfg.replace(**changes)


def training_parts(cfg: TrainConfig, windows: list[int]) -> tuple[TensorDictBase, nn.Module, LossModule]:
    """What :func:`~aed_rl.trainers.train` trains for ``cfg``: the training windows at the dataset rows
    ``windows`` (``B = len(windows)``; the stages run or come from the cache), the network and its loss,
    built from the same seed as ``train`` builds them."""
    # what train() builds them with: the one place the tests reach into the trainer's modules
    from aed_rl.trainers.policy_kinds import build_network, make_policy_loss, network_dims
    from aed_rl.trainers.training_buffer import state_normalizer

    dataset = DemonstrationDataset(cfg.dataset)
    prepared = prepare_stages(dataset, cfg)
    batch = make_window_sampler(dataset, cfg, prepared, state_normalizer(dataset))(torch.tensor(windows))
    torch.manual_seed(cfg.seed)
    dims = network_dims(cfg, dataset, prepared)
    network = build_network(cfg.policy, dataclasses.asdict(cfg.model_config()), dims,
                            switches=cfg.model_switches(), baseline=dataclasses.asdict(cfg.baseline))
    return batch, network, make_policy_loss(cfg, network, dims)
