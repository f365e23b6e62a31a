"""Print the versions of aed_rl and its core libraries, the model presets and the MuJoCo rendering backend."""
from __future__ import annotations

import argparse
import sys

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-gl", action="store_true", help="skip the rendering-backend probe")

def run(args: argparse.Namespace) -> int:
    import tensordict
    import torch
    import torchrl

    import aed_rl
    from aed_rl.config import PRESETS

    print(f"aed_rl {aed_rl.__version__}  torch {torch.__version__}  torchrl {torchrl.__version__}  "
          f"tensordict {tensordict.__version__}")
    for name, cfg in PRESETS.items():
        print(f"preset {name:5s}: d_a={cfg.model_dim} d_v={cfg.video_dim} layers={cfg.layers} "
              f"N={cfg.dictionary_size} L={cfg.memory_queries} V={cfg.intervals} H={cfg.horizon}")
    if not args.no_gl:
        from aed_rl.collectors.rendering import RenderingUnavailableError, select_mujoco_gl

        try:
            print(f"MuJoCo rendering: MUJOCO_GL={select_mujoco_gl()}")
        except RenderingUnavailableError as err:
            print(err, file=sys.stderr)
            return 1
    return 0