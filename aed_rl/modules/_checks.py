"""Input validation shared by the modules: clear ``ValueError``s naming the key and shape."""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["check_shape", "get_input"]


def check_shape(name: str, tensor: torch.Tensor, expected: Sequence[int | None | str]) -> None:
    """Raise ``ValueError`` unless ``tensor.shape`` matches ``expected``.

    ``expected`` holds ints (exact sizes), ``None`` or strings (a symbol, any
    size); ``name`` is the key or argument reported in the message.
    """
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor, got {type(tensor).__name__}")
    shape = tuple(tensor.shape)
    ok = len(shape) == len(expected) and all(
        not isinstance(e, int) or e == s for e, s in zip(expected, shape)
    )
    if not ok:
        spec = ", ".join(str(e) if e is not None else "*" for e in expected)
        raise ValueError(f"{name}: expected shape [{spec}], got {list(shape)}")


def get_input(tensordict: TensorDictBase, key: NestedKey, expected: Sequence[int | None | str]) -> torch.Tensor:
    """``tensordict[key]``, or a ``ValueError`` naming the missing key and its expected shape."""
    value = tensordict.get(key, None)
    if value is None:
        spec = ", ".join(str(e) for e in expected)
        raise ValueError(f"missing input key {key!r} (expected shape [{spec}])")
    check_shape(repr(key), value, expected)
    return value
