"""Compare two evaluations' success rates: exact McNemar on paired episodes, a two-proportion z-test."""
from __future__ import annotations

import argparse
import sys

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", help="an evaluation directory (with results.json) or its results.json; "
                                  "comma-separated ones are pooled (e.g. one per training seed)")
    parser.add_argument("b", help="the evaluation(s) to compare with, in the same order")


def run(args: argparse.Namespace) -> int:
    from aed_rl.analysis.significance import compare_evaluations, pooled_records

    try:
        comparison = compare_evaluations(pooled_records(args.a.split(",")), pooled_records(args.b.split(",")))
    except (FileNotFoundError, ValueError) as err:
        print(f"aed-rl compare: {err}", file=sys.stderr)
        return 2
    print(comparison.markdown((args.a, args.b)), end="")
    return 0
