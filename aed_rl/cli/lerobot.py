"""LeRobot datasets (layout v3.0) in and out: ``aed-rl import-lerobot`` and ``aed-rl export-lerobot``.

Each command is a class with the ``add_arguments(parser)`` / ``run(args)`` pair of a sub-command module; the
first line of its docstring is its line in ``aed-rl --help``. Needs the ``lerobot`` extra (pyarrow, PyAV).
"""
from __future__ import annotations

import argparse
import inspect

__all__ = ["ExportLeRobot", "ImportLeRobot"]


def _flush_left(command: type) -> type:
    """The class's docstring without its indentation, as ``aed-rl COMMAND --help`` prints it."""
    command.__doc__ = inspect.cleandoc(command.__doc__)
    return command


@_flush_left
class ImportLeRobot:
    """Import a local LeRobot v3 dataset (parquet + MP4) into a new aed_rl dataset directory.

        aed-rl import-lerobot SRC DST [--image-size 64] [--action action] [--state observation.state]
                                      [--cameras KEY,KEY] [--gripper-dims 6]

    Frames are resized to S x S per camera and laid side by side, cameras left to right in ``--cameras``
    order (default: every video feature in meta/info.json order); the task text is the instruction.
    Then train on it: ``aed-rl train --config demo_cpu dataset=DST``.
    """

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("src", help="the LeRobot dataset directory (holding meta/info.json)")
        parser.add_argument("dst", help="a new aed_rl dataset directory")
        parser.add_argument("--image-size", type=int, default=64, help="side S of each camera view (default 64)")
        parser.add_argument("--action", default="action", help="the feature stored as the action")
        parser.add_argument("--state", default="observation.state", help="the feature stored as the state")
        parser.add_argument("--cameras", default=None,
                            help="video features, comma separated, left to right (default: all, info.json order)")
        parser.add_argument("--gripper-dims", default=None,
                            help="comma-separated action dimensions that are grippers (default: those whose "
                                 "name contains 'gripper')")

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        from aed_rl.data.lerobot import from_lerobot

        gripper_dims = None
        if args.gripper_dims is not None:
            try:
                gripper_dims = [int(d) for d in args.gripper_dims.split(",") if d.strip()]
            except ValueError:
                raise ValueError(f"--gripper-dims is {args.gripper_dims!r}, expected comma-separated integers") \
                    from None
        cameras = None if args.cameras is None else [c.strip() for c in args.cameras.split(",") if c.strip()]
        ds = from_lerobot(args.src, args.dst, image_size=args.image_size, action=args.action, state=args.state,
                          cameras=cameras, gripper_dims=gripper_dims)
        m = ds.manifest
        print(f"imported {ds.num_episodes} episodes, {len(ds)} steps, {len(m.tasks)} tasks, cameras "
              f"{', '.join(m.cameras)} at {m.image_size}x{m.image_size}, action {m.action_dim}, state {m.state_dim}")
        print(f"dataset: {args.dst}")
        return 0


@_flush_left
class ExportLeRobot:
    """Export an aed_rl dataset to a new directory in LeRobot's v3 layout (parquet + one H.264 MP4 a camera).

        aed-rl export-lerobot SRC DST [--fps 20] [--crf 10]

    Each camera view becomes the video feature ``observation.images.<camera>``; ``meta/info.json`` is written
    last, so an interrupted export is no LeRobot dataset. ``aed-rl import-lerobot`` reads it back.
    """

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("src", help="an aed_rl dataset directory")
        parser.add_argument("dst", help="a new (or empty) directory for the LeRobot dataset")
        parser.add_argument("--fps", type=int, default=20, help="frames per second recorded (default 20)")
        parser.add_argument("--crf", type=int, default=10, help="H.264 constant rate factor (default 10)")

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        from aed_rl.data import DemonstrationDataset
        from aed_rl.data.lerobot import to_lerobot

        ds = DemonstrationDataset(args.src)
        to_lerobot(ds, args.dst, fps=args.fps, crf=args.crf)
        print(f"exported {ds.num_episodes} episodes, {len(ds)} steps to {args.dst} (LeRobot v3.0)")
        return 0

