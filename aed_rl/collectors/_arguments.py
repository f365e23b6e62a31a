"""Argument checks shared by collection and evaluation: one ``ValueError`` naming the argument."""
from __future__ import annotations

import argparse

__all__ = ["check_int", "int_at_least"]


def check_int(what: str, name: str, value, least: int, *, optional: bool = False) -> None:
    """Raise ``ValueError`` unless ``value`` is an int (not a bool) ``>= least``, or ``None`` when ``optional``.

    Examples:
        >>> check_int("evaluate", "max_steps", 0, 1, optional=True)
        Traceback (most recent call last):
            ...
        ValueError: evaluate: max_steps must be None or an int >= 1, got 0
    """
    if optional and value is None:
        return
    if not isinstance(value, int) or isinstance(value, bool) or value < least:
        raise ValueError(f"{what}: {name} must be {'None or ' * optional}an int >= {least}, got {value!r}")


def int_at_least(least: int):
    """An ``argparse`` ``type=`` for ints ``>= least``: a bad value is refused naming the flag.

    Examples:
        >>> import argparse
        >>> parser = argparse.ArgumentParser()
        >>> _ = parser.add_argument("--videos", type=int_at_least(0))
        >>> parser.parse_args(["--videos", "2"]).videos
        2
    """
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < least:
            raise argparse.ArgumentTypeError(f"expected an int >= {least}, got {text!r}")
        return value
    parse.__name__ = f"int >= {least}"
    return parse
