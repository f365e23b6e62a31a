"""The library's progress notes go through Python's ``logging``: each module logs to its own
``logging.getLogger(__name__)`` (all under ``aed_rl``), INFO for progress (a stage started, a cached result
reused), WARNING for what needs a look (a run failed). A program that imports the library sees the warnings
(Python's default); the ``aed-rl`` command line, and each worker process of an experiment's launcher, show the
notes too through :func:`configure_logging`.
"""
from __future__ import annotations

import logging
import sys
from typing import TextIO

__all__ = ["LOGGER_NAME", "FORMAT", "configure_logging"]

#: The library's root logger: every module's logger is a child of it.
LOGGER_NAME = "aed_rl"
#: A record as the command line shows it: the message alone.
FORMAT = "%(message)s"


class _CurrentStderr(logging.StreamHandler):
    """Writes to ``sys.stderr`` as it is when a record comes (a redirect or a test's capture made later included),
    like :data:`logging.lastResort`."""

    def __init__(self) -> None:
        logging.Handler.__init__(self)

    @property
    def stream(self) -> TextIO:
        return sys.stderr


def configure_logging(level: int = logging.INFO) -> None:
    """Show the library's records of ``level`` and above, as :data:`FORMAT`, on the current ``sys.stderr``;
    replaces what an earlier call set up, so calling it again changes the level (the records still reach the
    root logger's handlers too)."""
    logger = logging.getLogger(LOGGER_NAME)
    for handler in [h for h in logger.handlers if isinstance(h, _CurrentStderr)]:
        logger.removeHandler(handler)
    handler = _CurrentStderr()
    handler.setFormatter(logging.Formatter(FORMAT))
    logger.addHandler(handler)
    logger.setLevel(level)
