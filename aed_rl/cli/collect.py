"""Collect scripted expert demonstrations of Meta-World / dm_control tasks into a new dataset directory.

    aed-rl collect --out DIR [--config FILE] [key=value ...] [--flags]

The settings are :class:`~aed_rl.collectors.collection.CollectConfig`'s keys (listed below): their defaults,
then ``--config FILE``, then ``key=value`` overrides, then the flags given.
"""
from __future__ import annotations

import argparse

__all__ = ["add_arguments", "run"]

#: The config keys that a flag sets too (``--image-size``: ``image_size``).
FLAGS = ("tasks", "episodes", "out", "image_size", "max_steps", "post_success_steps", "action_noise", "seed",
         "workers")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from aed_rl.cli.config_file import add_config_arguments
    from aed_rl.collectors.collection import POST_SUCCESS_STEPS, CollectConfig

    add_config_arguments(parser, CollectConfig())
    parser.add_argument("--tasks", default=None, help="task names or groups, comma separated (default: mt10)")
    parser.add_argument("--episodes", type=int, default=None, help="expert episodes attempted per task (10)")
    parser.add_argument("--out", default=None, help="a new dataset directory (or out= in the config)")
    parser.add_argument("--image-size", type=int, default=None, help="side of each camera view (64)")
    parser.add_argument("--max-steps", type=int, default=None, help="env step limit (default: the env's)")
    parser.add_argument("--post-success-steps", type=int, default=None,
                        help=f"steps recorded after the first success ({POST_SUCCESS_STEPS})")
    parser.add_argument("--action-noise", type=float, default=None,
                        help="std of Gaussian noise on the executed expert actions; clean ones are recorded (DART)")
    parser.add_argument("--seed", type=int, default=None, help="collection seed (0)")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes (default: one per core; in-process below 20 episodes)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from aed_rl.cli.config_file import command_config
    from aed_rl.collectors.collection import CollectConfig, collect_demonstrations

    flags = {key: getattr(args, key) for key in FLAGS}
    if flags["tasks"] is not None:
        flags["tasks"] = tuple(name.strip() for name in flags["tasks"].split(",") if name.strip())
    cfg = command_config(CollectConfig, args, flags)
    if not cfg.out:
        raise ValueError("no dataset directory: give --out DIR (or out=DIR, or out in the --config file)")
    report = collect_demonstrations(
        list(cfg.tasks), cfg.episodes, cfg.out, image_size=cfg.image_size, max_steps=cfg.max_steps,
        post_success_steps=cfg.post_success_steps, action_noise=cfg.action_noise, seed=cfg.seed,
        workers=cfg.workers, progress=not args.no_progress,
    )
    print(report.table())
    print(f"dataset: {cfg.out}")
    return 0
