"""Pause other processes while a benchmark measures, and resume them however it ends.

On these machines an experiment often holds both cores while a benchmark has to be timed; the figures in
``docs/benchmarks.md`` were measured with the experiment's processes stopped (``SIGSTOP``) and resumed
(``SIGCONT``) afterwards. This does that for any command:

    python benchmarks/pausing.py --pattern "aed_rl.cli experiment" -- python benchmarks/bench_inference.py

Every process whose command line contains ``--pattern`` (or given by ``--pid``), and all their descendants
(a launcher's worker processes and their environment workers), is stopped before the command starts and
continued when it ends: on success, failure, Ctrl-C or ``SIGTERM``. A stopped process loses only wall
time; its own timers (``time.perf_counter``) will count the pause. Linux only (it reads ``/proc``).
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["matching_processes", "paused", "process_tree"]


def _parents() -> dict[int, int]:
    """``pid -> parent pid`` of every process now alive."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            # the command name (field 2) is in parentheses and may hold spaces: split after its last ")"
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # ended while listed
        parents[int(stat.parent.name)] = int(fields[1])
    return parents


def process_tree(pids: Iterable[int]) -> list[int]:
    """``pids`` and all their descendants, parents before children."""
    parents = _parents()
    tree = [pid for pid in dict.fromkeys(pids) if pid in parents]
    for pid in tree:  # grows while iterated: breadth first
        tree += [child for child, parent in parents.items() if parent == pid and child not in tree]
    return tree


def matching_processes(pattern: str) -> list[int]:
    """Processes whose command line contains ``pattern``, but this one and its ancestors."""
    parents, own = _parents(), set()
    pid = os.getpid()
    while pid > 0:
        own.add(pid)
        pid = parents.get(pid, 0)
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            text = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if pattern in text and int(cmdline.parent.name) not in own:
            found.append(int(cmdline.parent.name))
    return sorted(found)


@contextmanager
def paused(pids: Iterable[int]) -> Iterator[list[int]]:
    """Stop ``pids`` and their descendants for the ``with`` block; continue them when it ends (also on an
    exception). Yields the stopped pids."""
    tree = process_tree(pids)
    stopped = []
    try:
        for pid in tree:
            try:
                os.kill(pid, signal.SIGSTOP)
                stopped.append(pid)
            except ProcessLookupError:
                pass
        yield stopped
    finally:
        for pid in reversed(stopped):
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass


def _terminate(signum, frame):
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pattern", action="append", default=[], help="pause processes whose command line "
                        "contains this (repeatable)")
    parser.add_argument("--pid", action="append", type=int, default=[], help="pause this process (repeatable)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command to run while paused")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("no command to run: write it after --")
    pids = [*args.pid, *(pid for pattern in args.pattern for pid in matching_processes(pattern))]
    signal.signal(signal.SIGTERM, _terminate)
    with paused(pids) as stopped:
        print(f"paused {len(stopped)} processes: {' '.join(map(str, stopped)) or '-'}", file=sys.stderr)
        return subprocess.run(command).returncode


if __name__ == "__main__":
    raise SystemExit(main())
