"""The main job end to end on a CPU: collect MT10 demonstrations, train every stage, evaluate, print the table."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from aed_rl.cli.device_flag import add_device_argument, with_device

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="a smoke run of a few minutes")
    parser.add_argument("--workdir", default="runs/demo", help="where data, caches, runs and results go")
    add_device_argument(parser)
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="training config overrides")


def run(args: argparse.Namespace) -> int:
    from aed_rl.demo import run_demo

    start = time.perf_counter()
    summary = run_demo(args.workdir, quick=args.quick, overrides=with_device(args.overrides, args.device))
    table = Path(summary["eval_dir"]) / "results.md" if "eval_dir" in summary else None
    print(table.read_text() if table is not None and table.exists() else summary)
    stages = ", ".join(f"{name} {seconds:.0f} s" for name, seconds in summary["timings"].items())
    print(f"mean success {100 * summary['mean_success_rate']:.1f} % | {stages} | "
          f"total {time.perf_counter() - start:.0f} s")
    return 0
