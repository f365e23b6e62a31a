"""Initialisers of the learned tables the modules own, and a reset that re-draws every learned tensor."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

__all__ = ["modulation_table", "position_table", "redraw_", "reinitialize"]


def position_table(*shape: int) -> torch.Tensor:
    """A learned positional (or query) table ``N(0, 0.02^2)`` of ``shape``."""
    return torch.randn(*shape) * 0.02


def modulation_table(rows: int, dim: int, scale_rows: Sequence[int] = ()) -> torch.Tensor:
    """adaLN modulation ``[rows, dim]``: ``N(0, 1/dim)``, plus 1 on the ``scale_rows`` (scales act as ``x * scale``)."""
    table = torch.randn(rows, dim) / dim**0.5
    table[list(scale_rows)] += 1.0
    return table


def redraw_(parameter: nn.Parameter, table: torch.Tensor) -> None:
    """Copy a freshly drawn ``table`` into ``parameter`` in place."""
    with torch.no_grad():
        parameter.copy_(table)


def reinitialize(module: nn.Module) -> None:
    """Re-draw every learned tensor of ``module``: each submodule's ``reset_parameters``, the root's included.

    Children reset before their parents, so a parent's own init of a child's
    weights (e.g. the dictionary's table scale) wins, as in ``__init__``.
    Unlike ``TensorDictModuleBase.reset_parameters_recursive`` this reaches
    plain ``nn.Module``s, the root's own tables and ``nn.MultiheadAttention``'s
    projections (its reset is private).
    """
    for submodule in reversed(list(module.modules())):
        if isinstance(submodule, nn.MultiheadAttention):
            submodule._reset_parameters()
        reset = getattr(submodule, "reset_parameters", None)
        if callable(reset):
            reset()
