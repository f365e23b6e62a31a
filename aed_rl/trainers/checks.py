"""Number checks of the typed configs: a bad value is refused naming its key, not found later as a NaN loss.

Examples:
    >>> positive("OptimConfig", lr=float("nan"))
    Traceback (most recent call last):
        ...
    ValueError: OptimConfig: lr must be a finite number > 0, got nan
"""
from __future__ import annotations

import math
from collections.abc import Callable

__all__ = ["positive", "non_negative", "fraction"]


def _check(owner: str, values: dict, ok: Callable[[float], bool], expected: str) -> None:
    """Refuse a value of ``values`` (name -> number) that is not a number for which ``ok`` holds: NaN fails
    every comparison, so it is refused by every check."""
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not ok(value):
            raise ValueError(f"{owner}: {name} must be {expected}, got {value!r}")


def positive(owner: str, **values) -> None:
    """Each of ``values`` is a finite number > 0."""
    _check(owner, values, lambda v: 0 < v < math.inf, "a finite number > 0")


def non_negative(owner: str, **values) -> None:
    """Each of ``values`` is a finite number >= 0."""
    _check(owner, values, lambda v: 0 <= v < math.inf, "a finite number >= 0")


def fraction(owner: str, **values) -> None:
    """Each of ``values`` is a number in [0, 1)."""
    _check(owner, values, lambda v: 0 <= v < 1, "a number in [0, 1)")
