"""Collect scripted expert demonstrations of Meta-World / dm_control tasks into a new dataset directory."""
from __future__ import annotations

import argparse

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from aed_rl.collectors.collection import POST_SUCCESS_STEPS

    parser.add_argument("--tasks", default="mt10", help="task names or groups, comma separated (default: mt10)")
    parser.add_argument("--episodes", type=int, default=10, help="expert episodes attempted per task")
    parser.add_argument("--out", required=True, help="a new dataset directory")
    parser.add_argument("--image-size", type=int, default=64, help="side of each camera view")
    parser.add_argument("--max-steps", type=int, default=None, help="env step limit (default: the env's)")
    parser.add_argument("--post-success-steps", type=int, default=POST_SUCCESS_STEPS,
                        help="steps recorded after the first success")
    parser.add_argument("--action-noise", type=float, default=0.0,
                        help="std of Gaussian noise on the executed expert actions; clean ones are recorded (DART)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None,
                        help="processes (default: one per core; in-process below 20 episodes)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from aed_rl.collectors.collection import collect_demonstrations

    report = collect_demonstrations(
        args.tasks, args.episodes, args.out, image_size=args.image_size, max_steps=args.max_steps,
        post_success_steps=args.post_success_steps, action_noise=args.action_noise, seed=args.seed,
        workers=args.workers, progress=not args.no_progress,
    )
    print(report.table())
    print(f"dataset: {args.out}")
    return 0
