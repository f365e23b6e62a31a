"""What a case's run gave, sorted into the catalogue's outcomes.

A case runs the CLI in this process (:func:`run_cli`, stderr captured), in a
subprocess with a timeout (:func:`run_subprocess`: hangs, kills, locks held by
another process, file-size limits) or calls the API (:func:`expect_error`,
:func:`expect_works`), and returns a :class:`Verdict`:

* ``clear``: a one-line refusal naming the token (exit 2, or what the case expects), or the correct behaviour;
* ``silent``: exit 0 / no error where one was due, or a wrong result;
* ``traceback``: an exception or a printed traceback reaches the user;
* ``unclear``: an error, but its message lacks the token, is multi-line, or has another exit code;
* ``lost``: data destroyed or overwritten;
* ``hung``: the timeout expired.

Examples:
    >>> judge_refusal(Run(code=2, stderr="aed-rl train: /d/steps/action.memmap is 12 bytes short\\n"), "action.memmap")
    Verdict(outcome=<Outcome.CLEAR: 'clear'>, detail='exit 2: aed-rl train: /d/steps/action.memmap is 12 bytes short')
    >>> judge_refusal(Run(code=0, stderr=""), "action.memmap").outcome.value
    'silent'
    >>> expect_error(lambda: int("x"), "invalid literal").outcome.value
    'clear'
    >>> expect_error(lambda: [][1], "index").outcome.value
    'traceback'
"""
from __future__ import annotations

import contextlib
import enum
import hashlib
import importlib.util
import io
import os
import re
import signal
import subprocess
import sys
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

__all__ = ["Outcome", "Verdict", "Run", "run_cli", "run_subprocess", "judge_refusal", "expect_error",
           "expect_works", "snapshot", "changed_files", "REPO_ROOT", "SUBPROCESS_PATH"]

#: This catalogue's checkout, and the one whose ``aed_rl`` it tries (the one this process imported:
#: another checkout's under ``PYTHONPATH``, to measure it); subprocesses import the same.
REPO_ROOT = Path(__file__).resolve().parents[2]
AED_RL_ROOT = Path(importlib.util.find_spec("aed_rl").origin).resolve().parents[1]
SUBPROCESS_PATH = os.pathsep.join(dict.fromkeys(map(str, (AED_RL_ROOT, REPO_ROOT))))


class Outcome(str, enum.Enum):
    CLEAR = "clear"
    SILENT = "silent"
    TRACEBACK = "traceback"
    UNCLEAR = "unclear"
    LOST = "lost"
    HUNG = "hung"


@dataclass
class Verdict:
    outcome: Outcome
    detail: str = ""


@dataclass
class Run:
    """One CLI run: exit code (``None``: killed by the timeout), output, the exception that escaped."""

    code: int | None
    stdout: str = ""
    stderr: str = ""
    exception: BaseException | None = None
    seconds: float = 0.0


def run_cli(argv: Sequence[str]) -> Run:
    """``aed_rl.cli.main(argv)`` in this process; an exception escaping it is recorded, not raised."""
    from aed_rl.cli import main

    out, err = io.StringIO(), io.StringIO()
    start = time.perf_counter()
    # warnings are recorded (and dropped), not printed: they are no part of a message
    with warnings.catch_warnings(record=True), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code, exception = main([str(a) for a in argv]), None
        except SystemExit as exit_:  # argparse
            code, exception = exit_.code if isinstance(exit_.code, int) else 1, None
        except Exception as raised:  # noqa: BLE001 — what reaches the user is the finding
            code, exception = 1, raised
            err.write("".join(traceback.format_exception(raised)))
    return Run(code, out.getvalue(), err.getvalue(), exception, time.perf_counter() - start)


def run_subprocess(argv: Sequence[str], *, timeout: float, file_size_limit: int | None = None,
                   memory_limit: int | None = None,
                   on_start: Callable[[subprocess.Popen], None] | None = None) -> Run:
    """``python argv...`` with this checkout's ``aed_rl``, one torch thread, an optional ``RLIMIT_FSIZE`` /
    ``RLIMIT_AS`` (bytes) and a timeout (then the whole process group is killed and ``code`` is ``None``).
    ``on_start(process)`` runs once the process is started (e.g. to kill one of its workers); the timeout
    counts from its return."""
    import resource

    def limits() -> None:
        os.setsid()
        if file_size_limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_size_limit, file_size_limit))
        if memory_limit is not None:
            resource.setrlimit(resource.RLIMIT_AS, (memory_limit, memory_limit))

    env = dict(os.environ, PYTHONPATH=SUBPROCESS_PATH, OMP_NUM_THREADS="1")
    env.pop("AED_RL_TRACEBACK", None)
    start = time.perf_counter()
    process = subprocess.Popen([sys.executable, *map(str, argv)], cwd=AED_RL_ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=limits)
    try:
        if on_start is not None:
            on_start(process)
        out, err = process.communicate(timeout=timeout)
        code = process.returncode
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        out, err = process.communicate()
        code = None
    return Run(code, out, err, seconds=time.perf_counter() - start)


#: stderr lines that are no message: logging records (torchrl's, absl's) and ``warnings`` output.
_NOISE = re.compile(r"\[(DEBUG|INFO|WARNING)\]|^(DEBUG|INFO|WARNING):|\w+Warning: ")


def _message(stderr: str) -> list[str]:
    """The lines of ``stderr`` that form its message: argparse's usage block, log records and warnings
    (with the source line ``warnings`` prints under each) dropped.

    Examples:
        >>> _message("x.py:3: RuntimeWarning: slow\\n  slow()\\naed-rl eval: bad --seed\\n")
        ['aed-rl eval: bad --seed']
    """
    lines = [line for line in stderr.splitlines() if line.strip()]
    for i, line in enumerate(lines):  # argparse: "usage: ..." (wrapped) then "prog: error: ..."
        if ": error: " in line and any(previous.startswith("usage:") for previous in lines[:i]):
            return lines[i:]
    kept, after_warning = [], False
    for line in lines:
        if _NOISE.search(line) or (after_warning and line.startswith(" ")):
            after_warning = "Warning: " in line or (after_warning and line.startswith(" "))
            continue
        after_warning = False
        kept.append(line)
    return kept


def _has_tokens(text: str, tokens: Sequence[str | tuple[str, ...]]) -> list:
    """The tokens missing from ``text`` (case-insensitive); a tuple is satisfied by any of its members."""
    low = text.lower()
    return [t for t in tokens if not any(alt.lower() in low for alt in ((t,) if isinstance(t, str) else t))]


def judge_refusal(run: Run, *tokens: str | tuple[str, ...], code: int | None = 2) -> Verdict:
    """A refusal was due: exit ``code`` (``None``: any non-zero) with a one-line stderr naming every token."""
    lines = _message(run.stderr)
    shown = " | ".join(lines)[:400]
    if run.code is None:
        return Verdict(Outcome.HUNG, f"no exit within {run.seconds:.0f} s; stderr: {shown}")
    if run.exception is not None or "Traceback (most recent call last)" in run.stderr:
        last = lines[-1] if lines else ""
        return Verdict(Outcome.TRACEBACK, f"exit {run.code}: {last[:300]}")
    if run.code == 0:
        return Verdict(Outcome.SILENT, f"exit 0; stdout: {run.stdout.strip()[-200:]!r}; stderr: {shown}")
    if (code is not None and run.code != code) or len(lines) != 1:
        return Verdict(Outcome.UNCLEAR, f"exit {run.code}, {len(lines)} line(s): {shown}")
    if missing := _has_tokens(lines[0], tokens):
        return Verdict(Outcome.UNCLEAR, f"exit {run.code}, message lacks {missing}: {shown}")
    return Verdict(Outcome.CLEAR, f"exit {run.code}: {lines[0][:300]}")


def expect_error(call: Callable[[], object], *tokens: str | tuple[str, ...],
                 errors: tuple[type[BaseException], ...] = (ValueError,)) -> Verdict:
    """An API refusal was due: ``call()`` raises one of ``errors`` with a one-line message naming every token."""
    try:
        result = call()
    except errors as err:
        message = str(err).strip()
        if "\n" in message:
            return Verdict(Outcome.UNCLEAR, f"{type(err).__name__}, multi-line: {message[:300]!r}")
        if missing := _has_tokens(message, tokens):
            return Verdict(Outcome.UNCLEAR, f"{type(err).__name__} lacks {missing}: {message[:300]}")
        return Verdict(Outcome.CLEAR, f"{type(err).__name__}: {message[:300]}")
    except Exception as err:  # noqa: BLE001
        return Verdict(Outcome.TRACEBACK, _first_line(err))
    return Verdict(Outcome.SILENT, f"no error; returned {type(result).__name__}")


def expect_works(call: Callable[[], str | None]) -> Verdict:
    """The correct behaviour was due: ``call()`` returns ``None`` when it holds, or what was wrong (``silent``);
    an exception is ``traceback``."""
    try:
        wrong = call()
    except Exception as err:  # noqa: BLE001
        return Verdict(Outcome.TRACEBACK, _first_line(err))
    return Verdict(Outcome.SILENT, wrong) if wrong else Verdict(Outcome.CLEAR, "behaves as documented")


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[0][:300] if lines else ''}"


def snapshot(*roots: Path) -> dict[Path, str]:
    """Path -> sha256 of every file under ``roots`` (a file itself counts as a root)."""
    files = [p for root in roots for p in ([root] if root.is_file() else sorted(root.rglob("*"))) if p.is_file()]
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def changed_files(before: dict[Path, str]) -> list[str]:
    """Names of the files of ``before`` that are now different or gone."""
    return [p.name for p, digest in before.items()
            if not p.is_file() or hashlib.sha256(p.read_bytes()).hexdigest() != digest]
