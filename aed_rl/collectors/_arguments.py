"""Argument checks shared by collection and evaluation: one ``ValueError`` naming the argument."""
from __future__ import annotations

__all__ = ["check_int"]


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
