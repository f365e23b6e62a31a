"""Train: the stages (FAST tokenizer, video VAE, frozen features), then the world action model or a baseline.

    aed-rl train --config demo_cpu dataset=data/demo [key=value ...] [--resume]

``--config`` takes a shipped config's name (``tiny``, ``demo_cpu``, ``mt10_cpu``) or a path to a TOML
file; ``key=value`` overrides go on top (``policy=flow_matching``, ``act`` or ``diffusion`` trains a
baseline instead of the AED model). The keys, with their defaults, are listed below.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import sys

from aed_rl.cli.config_keys import ConfigKey, attribute_docs, config_keys, keys_text
from aed_rl.cli.device_flag import add_device_argument, with_device

__all__ = ["add_arguments", "run", "train_config_keys"]


def _model_keys() -> list[ConfigKey]:
    """``model.*``: the :class:`~aed_rl.config.ModelConfig` sizes (defaults: the preset's) and the switches."""
    from aed_rl.config import ModelConfig
    from aed_rl.modules import AEDWorldActionModel

    docs = attribute_docs(ModelConfig)
    keys = [ConfigKey(f"model.{f.name}", "<preset>", docs.get(f.name, "")) for f in dataclasses.fields(ModelConfig)]
    defaults = inspect.signature(AEDWorldActionModel).parameters
    for name, choices in AEDWorldActionModel.SWITCHES.items():
        keys.append(ConfigKey(f"model.{name}", repr(defaults[name].default),
                              f"architecture switch, one of {', '.join(choices)}."))
    return keys


def train_config_keys() -> list[ConfigKey]:
    """Every key of a training config, in :class:`~aed_rl.trainers.TrainConfig` order, ``model`` expanded."""
    from aed_rl.trainers.configuration import TrainConfig

    keys = []
    for key in config_keys(TrainConfig()):
        keys += _model_keys() if key.name == "model" else [key]
    return keys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = keys_text(train_config_keys(), "; <preset>: the size the preset gives")
    parser.add_argument("--config", default=None,
                        help="a shipped config's name (tiny, demo_cpu, mt10_cpu) or a path to a TOML file")
    parser.add_argument("--resume", action="store_true",
                        help="continue <run_dir>/checkpoint.pt (same settings and data; optim.steps may grow)")
    add_device_argument(parser)
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. optim.steps=2000 model.layers=2 dataset=data/mt10")


def run(args: argparse.Namespace) -> int:
    """Train. A bad config, dataset or checkpoint, a busy run_dir, a non-finite loss (``ValueError``s) or a
    missing file end in one line and exit 2 through :func:`aed_rl.cli.main`, a config value of the wrong type
    (``TypeError``) here; never in a traceback."""
    from aed_rl.configs import find_config
    from aed_rl.trainers.configuration import TrainConfig
    from aed_rl.trainers.overrides import load_config
    from aed_rl.trainers.trainer import train

    try:
        cfg = load_config(TrainConfig, None if args.config is None else find_config(args.config),
                          with_device(args.overrides, args.device))
    except TypeError as err:
        print(f"aed-rl train: {err}", file=sys.stderr)
        return 2
    result = train(cfg, resume=args.resume)
    import torch.distributed as dist

    if dist.is_initialized():  # under torchrun: left to the interpreter's exit, a rank can abort
        dist.destroy_process_group()
    print(f"trained {result.steps} steps: final loss {result.losses[-1] if result.losses else float('nan'):.4f}, "
          f"{result.samples_per_second:.1f} samples/s, data wait {100 * result.data_wait_fraction:.1f} %")
    print(f"policy: {cfg.policy}, {result.parameters / 1e6:.2f} M trainable parameters")
    print(f"checkpoint: {result.checkpoint}")
    return 0
