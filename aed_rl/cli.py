"""The ``aed-rl`` command line.

Each sub-command lives in the package that owns it and registers itself here
through :data:`COMMANDS` (name -> ``(add_arguments, run)``), so this file stays a
thin dispatcher.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable

__all__ = ["main", "COMMANDS"]


def _info_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-gl", action="store_true", help="skip the rendering-backend probe")


def _info(args: argparse.Namespace) -> int:
    import tensordict
    import torch
    import torchrl

    import aed_rl
    from aed_rl.config import PRESETS

    print(f"aed_rl {aed_rl.__version__}  torch {torch.__version__}  torchrl {torchrl.__version__}  "
          f"tensordict {tensordict.__version__}")
    for name, cfg in PRESETS.items():
        print(f"preset {name:5s}: d_a={cfg.action_dim} d_v={cfg.video_dim} layers={cfg.layers} "
              f"N={cfg.dictionary_size} L={cfg.memory_queries} V={cfg.intervals} H={cfg.horizon}")
    if not args.no_gl:
        from aed_rl.collectors.rendering import RenderingUnavailableError, select_mujoco_gl

        try:
            print(f"MuJoCo rendering: MUJOCO_GL={select_mujoco_gl()}")
        except RenderingUnavailableError as err:
            print(err, file=sys.stderr)
            return 1
    return 0


def _collect_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.collectors.collection import add_collect_arguments

    add_collect_arguments(parser)


def _collect(args: argparse.Namespace) -> int:
    from aed_rl.collectors.collection import run_collect

    return run_collect(args)


def _train_args(parser: argparse.ArgumentParser) -> None:
    from aed_rl.trainers.train_cli import add_train_arguments

    add_train_arguments(parser)


def _train(args: argparse.Namespace) -> int:
    from aed_rl.trainers.train_cli import run_train

    return run_train(args)


COMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]] = {
    "info": (_info_args, _info),
    "collect": (_collect_args, _collect),
    "train": (_train_args, _train),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aed-rl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (add_arguments, _) in COMMANDS.items():
        add_arguments(sub.add_parser(name))
    args = parser.parse_args(argv)
    return COMMANDS[args.command][1](args)


if __name__ == "__main__":
    sys.exit(main())
