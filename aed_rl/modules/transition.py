"""Transition predictor ``G`` of the motion-aware transition loss (paper Eq. 7)."""
from __future__ import annotations

import torch
from torch import nn

from aed_rl.modules._checks import check_shape
from aed_rl.modules.attention import QueryBlock

__all__ = ["TransitionPredictor"]


class TransitionPredictor(nn.Module):
    """``Delta h_hat = G(h_t', u_t'^Delta)``.

    ``blocks`` x (self-attention over the start-frame feature tokens ->
    cross-attention to the action hidden states, padded ones masked out ->
    FFN), at width ``hidden_dim``, then a linear head back to ``d_z``.

    Args:
        feature_dim: ``d_z`` of the frozen target features ``h``.
        hidden_dim: ``d_a``, the action expert's width (``u``).
        heads: attention heads (divides ``hidden_dim``).
        blocks: paper 3.

    Keyword Args:
        mlp_ratio: FFN expansion.

    Examples:
        >>> import torch
        >>> g = TransitionPredictor(feature_dim=16, hidden_dim=32, heads=2, blocks=3)
        >>> h, u = torch.randn(5, 6, 16), torch.randn(5, 8, 32)
        >>> valid = torch.arange(8) < torch.tensor([[2], [4], [8], [1], [6]])
        >>> g(h, u, valid).shape
        torch.Size([5, 6, 16])
    """

    def __init__(self, *, feature_dim: int, hidden_dim: int, heads: int, blocks: int = 3, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.feature_dim, self.hidden_dim = feature_dim, hidden_dim
        self.embed = nn.Linear(feature_dim, hidden_dim)
        self.blocks = nn.ModuleList(QueryBlock(hidden_dim, hidden_dim, heads, mlp_ratio=mlp_ratio) for _ in range(blocks))
        self.norm = nn.LayerNorm(hidden_dim)
        self.head = nn.Linear(hidden_dim, feature_dim)

    def forward(self, h: torch.Tensor, u: torch.Tensor, u_valid: torch.Tensor) -> torch.Tensor:
        """``h: [N, B_z, d_z]``, ``u: [N, S, d_a]``, ``u_valid: bool [N, S]`` -> ``delta_h_hat: [N, B_z, d_z]``."""
        check_shape("h", h, (None, None, self.feature_dim))
        check_shape("u", u, (h.shape[0], None, self.hidden_dim))
        check_shape("u_valid", u_valid, tuple(u.shape[:2]))
        x = self.embed(h)
        for block in self.blocks:
            x = block(x, u, key_valid=u_valid.bool())
        return self.head(self.norm(x))
