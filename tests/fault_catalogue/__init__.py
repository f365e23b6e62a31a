"""Issue 18's catalogue of fault and bad-input cases (see :mod:`.cases`), run by
``tests/test_fault_catalogue.py`` (each case must be ``clear``) and ``benchmarks/fault_catalogue.py`` (the
figures: cases tried, and how many are clear, silent, traceback, unclear, lost or hung)."""
from __future__ import annotations

import time
import traceback
from pathlib import Path

from .cases import CASES, ITEMS, Case
from .fixtures import Shared, Workspace
from .judge import Outcome, Verdict

__all__ = ["CASES", "ITEMS", "Case", "Outcome", "Verdict", "Shared", "run_case"]


def run_case(case: Case, shared: Shared, root: str | Path) -> tuple[Verdict, float]:
    """``(verdict, seconds)`` of ``case`` run in the new directory ``root``; an exception escaping the case
    (its set-up met an error of the code under test) counts as ``traceback``."""
    start = time.perf_counter()
    try:
        verdict = case.run(Workspace(root, shared))
    except Exception as err:  # noqa: BLE001
        where = traceback.extract_tb(err.__traceback__)[-1]
        verdict = Verdict(Outcome.TRACEBACK, f"escaped the case: {type(err).__name__}: "
                                             f"{str(err).strip()[:250]} ({Path(where.filename).name}:{where.lineno})")
    return verdict, time.perf_counter() - start
