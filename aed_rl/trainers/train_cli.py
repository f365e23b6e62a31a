"""``aed-rl train --config configs/x.toml [key=value ...] [--resume]``: stages + world-model training.

``policy=flow_matching`` (or ``act``, ``diffusion``) trains a baseline instead of the AED model.
"""
from __future__ import annotations

import argparse

__all__ = ["add_train_arguments", "run_train"]


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="a TOML experiment file (e.g. configs/mt10_cpu.toml)")
    parser.add_argument("--resume", action="store_true",
                        help="continue <run_dir>/checkpoint.pt (same settings and data; optim.steps may grow)")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. optim.steps=2000 model.layers=2 dataset=data/mt10")


def run_train(args: argparse.Namespace) -> int:
    from aed_rl.trainers.configuration import TrainConfig
    from aed_rl.trainers.overrides import load_config
    from aed_rl.trainers.trainer import train

    cfg = load_config(TrainConfig, args.config, args.overrides)
    result = train(cfg, resume=args.resume)
    print(f"trained {result.steps} steps: final loss {result.losses[-1] if result.losses else float('nan'):.4f}, "
          f"{result.samples_per_second:.1f} samples/s, data wait {100 * result.data_wait_fraction:.1f} %")
    print(f"policy: {cfg.policy}, {result.parameters / 1e6:.2f} M trainable parameters")
    print(f"checkpoint: {result.checkpoint}")
    return 0
