"""Dictionary encoder ``E``: visually condition ``f*`` on the memory (paper Eq. 6)."""
from __future__ import annotations

import torch
from torch import nn

from aed_rl.modules._checks import check_shape
from aed_rl.modules.attention import QueryBlock

__all__ = ["DictionaryEncoder"]


class DictionaryEncoder(nn.Module):
    """``e_v = E(f*, z_hat_v^h)``: cross-attention with ``f*`` as queries, then FFN.

    Paper: one block. The output is the ``V``-token prefix of the action expert.

    Args:
        dim: ``d_a`` (queries and memory share it).
        heads: ``psi``.
        blocks: number of blocks (paper: 1).

    Keyword Args:
        mlp_ratio: FFN expansion.

    Examples:
        >>> import torch
        >>> enc = DictionaryEncoder(dim=32, heads=2)
        >>> enc(torch.randn(2, 4, 32), torch.randn(2, 6, 32)).shape
        torch.Size([2, 4, 32])
    """

    def __init__(self, dim: int, heads: int, blocks: int = 1, *, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.dim = dim
        self.blocks = nn.ModuleList(
            QueryBlock(dim, dim, heads, self_attention=False, mlp_ratio=mlp_ratio) for _ in range(blocks)
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, f_star: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """``f_star: [B, V, d_a]``, ``memory: [B, L, d_a]`` -> ``e_v: [B, V, d_a]``."""
        check_shape("f_star", f_star, (None, None, self.dim))
        check_shape("visual memory", memory, (f_star.shape[0], None, self.dim))
        x = f_star
        for block in self.blocks:
            x = block(x, memory)
        return self.norm(x)
