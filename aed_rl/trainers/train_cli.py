"""``aed-rl train --config configs/x.toml [key=value ...] [--resume]``: stages + world-model training.

``policy=flow_matching`` (or ``act``, ``diffusion``) trains a baseline instead of the AED model.
"""
from __future__ import annotations

import argparse
import sys

__all__ = ["add_train_arguments", "run_train"]


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="a TOML experiment file (e.g. configs/mt10_cpu.toml)")
    parser.add_argument("--resume", action="store_true",
                        help="continue <run_dir>/checkpoint.pt (same settings and data; optim.steps may grow)")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. optim.steps=2000 model.layers=2 dataset=data/mt10")


def run_train(args: argparse.Namespace) -> int:
    """Train. A bad config, dataset or checkpoint, a busy run_dir, a non-finite loss (``ValueError``s) or a
    missing file end in one line and exit 2 through :func:`aed_rl.cli.main`, a config value of the wrong type
    (``TypeError``) here; never in a traceback."""
    from aed_rl.trainers.configuration import TrainConfig
    from aed_rl.trainers.overrides import load_config
    from aed_rl.trainers.trainer import train

    try:
        cfg = load_config(TrainConfig, args.config, args.overrides)
    except TypeError as err:
        print(f"aed-rl train: {err}", file=sys.stderr)
        return 2
    result = train(cfg, resume=args.resume)
    print(f"trained {result.steps} steps: final loss {result.losses[-1] if result.losses else float('nan'):.4f}, "
          f"{result.samples_per_second:.1f} samples/s, data wait {100 * result.data_wait_fraction:.1f} %")
    print(f"policy: {cfg.policy}, {result.parameters / 1e6:.2f} M trainable parameters")
    print(f"checkpoint: {result.checkpoint}")
    return 0
