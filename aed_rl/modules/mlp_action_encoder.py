"""The MLP action-encoding ablation (paper App. H.2): continuous endpoints -> ``f*``."""
from __future__ import annotations

import torch
from torch import nn

from aed_rl.modules._checks import check_shape
from aed_rl.modules._init import position_table, redraw_

__all__ = ["MLPActionEncoder"]


class MLPActionEncoder(nn.Module):
    """Encode aggregated actions with an MLP instead of the dictionary.

    ``f_j = p_j + MLP(a_hat^h[j])`` — the same output as
    :class:`ActionExperienceDictionary`, so it drops into the same place.

    Args:
        action_dim: ``d_f``.
        dim: ``d_a``.
        intervals: ``V``.

    Examples:
        >>> import torch
        >>> enc = MLPActionEncoder(action_dim=4, dim=32, intervals=4)
        >>> enc(torch.randn(2, 4, 4)).shape
        torch.Size([2, 4, 32])
    """

    def __init__(self, action_dim: int, dim: int, intervals: int) -> None:
        super().__init__()
        self.action_dim, self.intervals = action_dim, intervals
        self.mlp = nn.Sequential(nn.Linear(action_dim, dim), nn.GELU(), nn.Linear(dim, dim))
        self.position = nn.Parameter(position_table(intervals, dim))

    def reset_parameters(self) -> None:
        """Re-draw ``p`` (the MLP resets itself)."""
        redraw_(self.position, position_table(*self.position.shape))

    def forward(self, aggregated: torch.Tensor) -> torch.Tensor:
        """``aggregated: [*B, V, d_f]`` -> ``f_star: [*B, V, d_a]``."""
        check_shape("aggregated actions", aggregated, (*aggregated.shape[:-2], self.intervals, self.action_dim))
        return self.mlp(aggregated) + self.position
