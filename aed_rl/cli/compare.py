"""Compare two evaluations' success rates: exact McNemar on paired episodes, a two-proportion z-test, and the
difference with an interval that resamples the evaluations (training seeds) as well as the episodes."""
from __future__ import annotations

import argparse
import sys

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", help="an evaluation directory (with results.json) or its results.json; "
                                  "comma-separated ones are pooled (e.g. one per training seed)")
    parser.add_argument("b", help="the evaluation(s) to compare with, in the same order")
    parser.add_argument("--common", action="store_true",
                        help="compare on the episodes both sides ran (same task, index and seed), e.g. a shorter "
                             "evaluation against the first episodes of a longer one of the same seed")


def run(args: argparse.Namespace) -> int:
    from aed_rl.analysis.bootstrap import seed_bootstrap
    from aed_rl.analysis.significance import common_episodes, compare_runs, load_episode_records

    try:
        runs_a, runs_b = ([load_episode_records(path) for path in side.split(",")] for side in (args.a, args.b))
        if args.common:
            if len(runs_a) != len(runs_b):
                raise ValueError(f"--common pairs evaluation i of a with evaluation i of b: {len(runs_a)} against "
                                 f"{len(runs_b)}")
            runs_a, runs_b = map(list, zip(*(common_episodes(a, b) for a, b in zip(runs_a, runs_b))))
        comparison = compare_runs(runs_a, runs_b)
    except (FileNotFoundError, ValueError) as err:
        print(f"aed-rl compare: {err}", file=sys.stderr)
        return 2
    print(comparison.markdown((args.a, args.b)), end="")
    try:
        print(f"difference a - b: {seed_bootstrap(runs_a, runs_b).line()}")
    except ValueError as err:  # runs on other episodes: the rates and the z-test above still hold
        print(f"no bootstrap over seeds and episodes: {err}")
    return 0
