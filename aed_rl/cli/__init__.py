"""The ``aed-rl`` command line: one module a sub-command, each an ``add_arguments(parser)`` / ``run(args)`` pair.

The library functions they call live in the library (``collect_demonstrations``, ``train``, ``evaluate``,
``run_experiment``, ...); this package is the glue: flags, printing, exit codes, and the library's progress
notes (:mod:`aed_rl.logs`) shown on stderr, at INFO unless ``aed-rl -v`` (DEBUG) or ``-q`` (WARNING). The first
line of each sub-command module's docstring is its line in ``aed-rl --help``.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from types import ModuleType
from typing import Callable

import aed_rl
from aed_rl.cli import analyze, collect, compare, demo, evaluate, experiment, finetune, info, train
from aed_rl.cli.lerobot import ExportLeRobot, ImportLeRobot
from aed_rl.logs import configure_logging

#: The line under ``aed-rl --help``'s usage.
DESCRIPTION = "The Action Experience Dictionary for World Action Models: collect, train, evaluate, analyse."
#: Set to 1 to see the traceback behind a refusal.
TRACEBACK_ENV = "AED_RL_TRACEBACK"

__all__ = ["main", "COMMANDS", "TRACEBACK_ENV"]

#: Sub-command -> its module (``add_arguments``, ``run``; the docstring's first line is its help).
COMMANDS: dict[str, ModuleType] = {
    "info": info, "collect": collect, "train": train, "eval": evaluate, "demo": demo, "analyze": analyze,
    "experiment": experiment, "compare": compare, "finetune": finetune,
    "import-lerobot": ImportLeRobot, "export-lerobot": ExportLeRobot,
}


def build_parser() -> argparse.ArgumentParser:
    """The ``aed-rl`` parser with every sub-command's flags."""
    parser = argparse.ArgumentParser(prog="aed-rl", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"aed-rl {aed_rl.__version__}")
    chatter = parser.add_mutually_exclusive_group()
    chatter.add_argument("-v", "--verbose", action="store_true", help="also the library's debug notes (on stderr)")
    chatter.add_argument("-q", "--quiet", action="store_true",
                         help="only the library's warnings (no progress notes on stderr); results still print")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, command in COMMANDS.items():
        summary = command.__doc__.strip().splitlines()[0]
        command.add_arguments(sub.add_parser(name, help=summary, description=command.__doc__,
                                             formatter_class=argparse.RawDescriptionHelpFormatter))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # argparse takes positionals in one run, so `key=value` overrides after a flag
    # (`aed-rl experiment ablation --report optim.steps=10`) come back unparsed: they are overrides too.
    if extra and (not isinstance(getattr(args, "overrides", None), list)
                  or any(e.startswith("-") or "=" not in e for e in extra)):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if extra:
        args.overrides += extra
    configure_logging(logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO)
    return _run(args.command, COMMANDS[args.command].run, args)


def _run(command: str, run: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run one sub-command; bad input (``ValueError``, a missing file), a full disk and a dead worker
    process end in one line on stderr naming the file, key or argument, with exit 2 (1 for a full disk
    or a dead worker), never a traceback (unless ``AED_RL_TRACEBACK=1``); anything else is a bug and raises."""
    try:
        return run(args)
    except Exception as err:
        refusal = _refusal(err)
        if refusal is None or os.environ.get(TRACEBACK_ENV) == "1":
            raise
        message, code = refusal
        print(f"aed-rl {command}: {message}", file=sys.stderr)
        return code


def _refusal(err: Exception) -> tuple[str, int] | None:
    """``(one-line message, exit code)`` for an error of the input or of the machine; ``None`` for a bug."""
    from aed_rl.collectors.workers import WorkerDied
    from aed_rl.files import DiskFull, disk_full_cause

    def one_line(e: BaseException) -> str:
        return str(e).strip().replace("\n", " ") or type(e).__name__

    if isinstance(err, (DiskFull, WorkerDied)):
        return one_line(err), 1
    if (full := disk_full_cause(err)) is not None:
        return f"disk full: {one_line(full)}", 1
    if isinstance(err, (ValueError, FileNotFoundError)):
        return one_line(err), 2
    return None
