"""Where the proprio enters (the ``state_conditioning`` switch of the AED model and of the flow-matching baseline).

Both models always embed the state ``[B, d_s]`` as one extra conditioning token; a value here builds what
they add besides: ``(d_s, d_a) -> module or None``.
"""
from __future__ import annotations

from typing import Callable

from torch import nn

__all__ = ["STATE_CONDITIONINGS"]


def _token_only(state_dim: int, model_dim: int) -> None:
    return None


#: ``token``: the context token only (the paper's conditioning); ``token+actions``: also a learned projection
#: ``W_a state [B, 1, d_a]`` added to every action token, so the action expert reads the state (the goal, in
#: Meta-World) directly, as a diffusion policy's global conditioning does.
STATE_CONDITIONINGS: dict[str, Callable[[int, int], nn.Linear | None]] = {
    "token": _token_only,
    "token+actions": nn.Linear,
}
