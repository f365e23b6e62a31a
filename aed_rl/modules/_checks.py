"""Input validation shared by the modules: clear ``ValueError``s naming the key and shape."""
from __future__ import annotations

from numbers import Integral
from typing import Mapping, Sequence, TypeVar

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["check_dtype", "check_positive_int", "check_shape", "check_switch", "get_input"]

T = TypeVar("T")


def check_positive_int(owner: str, name: str, value: object) -> int:
    """``value`` as an int, or a ``ValueError`` naming ``owner``'s argument ``name`` unless it is an int >= 1."""
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 1:
        raise ValueError(f"{owner}: {name} must be a positive int, got {value!r}")
    return int(value)


def check_dtype(name: str, tensor: torch.Tensor, expected: torch.dtype | Sequence[torch.dtype]) -> None:
    """Raise ``ValueError`` naming ``name``, the tensor's dtype and the ``expected`` one(s) unless they match."""
    allowed = (expected,) if isinstance(expected, torch.dtype) else tuple(expected)
    if tensor.dtype not in allowed:
        spec = " or ".join(str(dtype) for dtype in allowed)
        raise ValueError(f"{name}: expected dtype {spec}, got {tensor.dtype}")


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


def get_input(tensordict: TensorDictBase, key: NestedKey, expected: Sequence[int | None | str],
              dtype: torch.dtype | Sequence[torch.dtype] | None = None) -> torch.Tensor:
    """``tensordict[key]``, or a ``ValueError`` naming the key: missing, of another shape than ``expected``, or
    (when ``dtype`` is given) of another dtype."""
    value = tensordict.get(key, None)
    if value is None:
        spec = ", ".join(str(e) for e in expected)
        raise ValueError(f"missing input key {key!r} (expected shape [{spec}])")
    check_shape(repr(key), value, expected)
    if dtype is not None:
        check_dtype(repr(key), value, dtype)
    return value


def check_switch(owner: str, name: str, value: object, registry: Mapping[str, T]) -> T:
    """``registry[value]``, or a ``ValueError`` naming ``owner``'s switch ``name``, the value and the allowed ones."""
    if not isinstance(value, str) or value not in registry:
        raise ValueError(f"{owner}: {name}={value!r}; expected one of {tuple(registry)}")
    return registry[value]
