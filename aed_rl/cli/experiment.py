"""Run a shipped (or your own) experiment: variants x seeds trained, evaluated and compared, resumable.

    aed-rl experiment ablation                   # aed_rl/configs/experiments/ablation.toml
    aed-rl experiment ablation --only Full --seeds 0 --steps 500 eval.episodes_per_task=2
    aed-rl experiment ablation --report          # the table of whatever has finished
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

__all__ = ["add_arguments", "run"]


def _seed_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds takes comma-separated integers, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from aed_rl.configs import EXPERIMENTS_DIR, shipped

    parser.add_argument("name", help=f"a shipped experiment ({', '.join(shipped(EXPERIMENTS_DIR))}) "
                                     "or a path to an experiment .toml file")
    parser.add_argument("--out", default="runs/experiments",
                        help="root of datasets, runs and reports (report: OUT/NAME/results.{json,md,png}; "
                             "OUT/NAME--key=value/ with overrides or --steps)")
    parser.add_argument("--only", action="append", default=[], metavar="VARIANT",
                        help="train/evaluate only this variant (repeatable; write --only=-MT for names that "
                             "start with '-'); the report still covers every variant")
    parser.add_argument("--seeds", type=_seed_list, default=None, help="seeds instead of the file's, e.g. 0,1")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps per run (= optim.steps=N)")
    parser.add_argument("--report", action="store_true", help="aggregate what has finished; run nothing")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="overrides of every run: training config keys, data.* and eval.*")


def run(args: argparse.Namespace) -> int:
    from aed_rl.experiments import ExperimentError, load_experiment, report_dir, run_experiment

    try:
        spec = load_experiment(args.name)
        if args.seeds:
            spec = dataclasses.replace(spec, seeds=args.seeds)
        overrides = [*args.overrides, *([f"optim.steps={args.steps}"] if args.steps else [])]
        run_experiment(spec, args.out, only=args.only, overrides=overrides, report_only=args.report,
                       progress=not args.no_progress)
    except ExperimentError as err:
        print(f"aed-rl experiment: {err}", file=sys.stderr)
        return 2
    print((report_dir(spec, args.out, overrides) / "results.md").read_text(), end="")
    return 0
