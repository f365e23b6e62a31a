"""Visual-memory compressor: history patch tokens -> ``L`` memory tokens (paper Eq. 5)."""
from __future__ import annotations

import torch
from torch import nn

from aed_rl.modules._checks import check_shape
from aed_rl.modules._init import position_table, redraw_
from aed_rl.modules.attention import QueryBlock

__all__ = ["VisualMemoryCompressor"]


class VisualMemoryCompressor(nn.Module):
    """Compress ``z_v^h`` into ``z_hat_v^h in R^{L x d_a}`` with ``L`` learnable queries.

    Each block: self-attention over the queries -> cross-attention to the
    historical patch tokens (``psi`` heads of width ``d_a / psi``, Eq. 5) -> FFN
    (paper: 2 blocks, ``L = 128``).

    Args:
        dim: query width ``d_a``.
        token_dim: width of the history patch tokens (``d_v``).
        queries: ``L``.
        heads: ``psi``.
        blocks: number of blocks.

    Keyword Args:
        mlp_ratio: FFN expansion.

    Examples:
        >>> import torch
        >>> mem = VisualMemoryCompressor(dim=32, token_dim=48, queries=4, heads=2, blocks=2)
        >>> mem(torch.randn(2, 40, 48)).shape
        torch.Size([2, 4, 32])
    """

    def __init__(self, dim: int, token_dim: int, queries: int, heads: int, blocks: int, *, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.token_dim = token_dim
        self.queries = nn.Parameter(position_table(queries, dim))
        self.blocks = nn.ModuleList(QueryBlock(dim, token_dim, heads, mlp_ratio=mlp_ratio) for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)

    def reset_parameters(self) -> None:
        """Re-draw the queries (the blocks reset themselves)."""
        redraw_(self.queries, position_table(*self.queries.shape))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """``tokens: [B, T, d_v]`` (all history patches) -> ``memory: [B, L, d_a]``."""
        check_shape("history visual tokens", tokens, (None, None, self.token_dim))
        x = self.queries.expand(tokens.shape[0], -1, -1)
        for block in self.blocks:
            x = block(x, tokens)
        return self.norm(x)
