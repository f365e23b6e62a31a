"""Visual-memory compressor: history patch tokens -> ``L`` memory tokens (paper Eq. 5)."""
from __future__ import annotations

import torch
from torch import nn

from aed_rl.modules._checks import check_positive_int, check_shape
from aed_rl.modules._init import position_table, redraw_
from aed_rl.modules._weight_cache import WeightCache
from aed_rl.modules.attention import QueryBlock

__all__ = ["VisualMemoryCompressor"]


class VisualMemoryCompressor(nn.Module):
    """Compress ``z_v^h`` into ``z_hat_v^h in R^{L x d_a}`` with ``L`` learnable queries.

    Each block: self-attention over the queries -> cross-attention to the
    historical patch tokens (``psi`` heads of width ``d_a / psi``, Eq. 5) -> FFN
    (paper: 2 blocks, ``L = 128``). The first block's self-attention sees only the learned queries: it runs
    once per batch, not per sample, and under inference mode once per weights.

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
        check_positive_int("VisualMemoryCompressor", "blocks", blocks)
        super().__init__()
        self.token_dim = token_dim
        self.queries = nn.Parameter(position_table(queries, dim))
        self.blocks = nn.ModuleList(QueryBlock(dim, token_dim, heads, mlp_ratio=mlp_ratio) for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)
        self._first_queries = WeightCache()

    def reset_parameters(self) -> None:
        """Re-draw the queries (the blocks reset themselves)."""
        redraw_(self.queries, position_table(*self.queries.shape))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """``tokens: [B, T, d_v]`` (all history patches) -> ``memory: [B, L, d_a]``."""
        check_shape("history visual tokens", tokens, (None, None, self.token_dim))
        first, *later = self.blocks
        # the queries' first self-attention does not depend on the input: once per batch (per weights at inference)
        x = self._first_queries.get(self._first_query_weights(), lambda: first.attend_self(self.queries[None]))
        x = first.attend_context(x.expand(tokens.shape[0], -1, -1), tokens)
        for block in later:
            x = block(x, tokens)
        return self.norm(x)

    def _first_query_weights(self) -> list[torch.Tensor]:
        """What the first block's attended queries ``[1, L, d_a]`` are computed from."""
        first = self.blocks[0]
        return [self.queries, *first.self_norm.parameters(), *first.self_attn.parameters()]
