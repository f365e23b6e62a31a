"""Attention primitives shared by the AED blocks (paper Sec. 3.2, Eq. 5).

Every attention goes through ``torch.nn.functional.scaled_dot_product_attention``
with an explicit boolean mask (``True`` = may attend).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Attention", "FeedForward", "QueryBlock", "attend"]


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """SDPA where query rows that may attend to nothing return zeros (never NaN).

    Args:
        q: ``[B, h, T_q, d_h]``; k, v: ``[B, h, T_k, d_h]``.
        mask: bool, broadcastable to ``[B, h, T_q, T_k]``, or ``None``.
    """
    if mask is None:
        return F.scaled_dot_product_attention(q, k, v)
    empty = ~mask.any(-1, keepdim=True)
    if mask.device.type != "meta" and bool(empty.any()):  # meta tensors (FLOP counting) hold no values
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask | empty)
        return out.masked_fill(empty, 0.0)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


class Attention(nn.Module):
    """Multi-head self- or cross-attention (paper Eq. 5).

    ``A_i = softmax(q w_q (z w_k)^T / sqrt(d_h)) z w_v`` per head, heads
    concatenated and fused by ``w_o``.

    Args:
        dim: query width.
        heads: number of heads ``psi``.

    Keyword Args:
        kv_dim: key/value input width (defaults to ``dim``).
        head_dim: per-head width (defaults to ``dim // heads``).

    Examples:
        >>> import torch
        >>> attn = Attention(32, 4, kv_dim=16)
        >>> attn(torch.randn(2, 5, 32), torch.randn(2, 7, 16)).shape
        torch.Size([2, 5, 32])
    """

    def __init__(self, dim: int, heads: int, *, kv_dim: int | None = None, head_dim: int | None = None) -> None:
        super().__init__()
        if head_dim is None:
            if dim % heads:
                raise ValueError(f"Attention: dim={dim} must be divisible by heads={heads}")
            head_dim = dim // heads
        kv_dim = dim if kv_dim is None else kv_dim
        self.heads, self.head_dim = heads, head_dim
        inner = heads * head_dim
        self.to_q = nn.Linear(dim, inner)
        self.to_kv = nn.Linear(kv_dim, 2 * inner)
        self.to_out = nn.Linear(inner, dim)

    def split_heads(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, T, h*d_h] -> [B, h, T, d_h]``."""
        return x.unflatten(-1, (self.heads, self.head_dim)).transpose(1, 2)

    def keys_values(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``context: [B, T_k, kv_dim]`` -> K, V ``[B, h, T_k, d_h]`` (cacheable when the context is fixed)."""
        k, v = self.to_kv(context).chunk(2, dim=-1)
        return self.split_heads(k), self.split_heads(v)

    def absorbed(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """The same attention as :meth:`forward` (to float tolerance) without projecting ``context`` to K/V.

        ``q_i k_j^T = (q_i W_k,h) z_j^T + q_i b_k,h`` per head: the bias term is the same for every key
        and cancels in the softmax, so the heads' queries, mapped into ``kv_dim``, attend to the raw
        ``z`` (one head of width ``kv_dim``, shared by all); since softmax rows sum to 1,
        ``softmax(.) (z W_v,h + b_v,h) = (softmax(.) z) W_v,h + b_v,h``. Cheaper when
        ``kv_dim < heads * head_dim`` and the context is long (the visual memory reads ``(V+1) R`` latents
        of ``c_z = 16`` channels). ``x: [B, T_q, dim]``, ``context: [B, T_k, kv_dim]`` -> ``[B, T_q, dim]``.
        """
        B, T, _ = x.shape
        h, d, c = self.heads, self.head_dim, self.to_kv.in_features
        w_k, w_v = self.to_kv.weight.view(2, h, d, c).unbind(0)
        q = self.split_heads(self.to_q(x)) @ w_k  # [B, h, T_q, c]
        z = context.unsqueeze(1)
        out = F.scaled_dot_product_attention(q.reshape(B, 1, h * T, c), z, z, scale=d**-0.5)
        out = out.view(B, h, T, c) @ w_v.transpose(1, 2)  # [B, h, T_q, d]
        return self.to_out(out.transpose(1, 2).flatten(2) + self.to_kv.bias[h * d :])

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        *,
        key_valid: torch.Tensor | None = None,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``x: [B, T_q, dim]``, ``context: [B, T_k, kv_dim]`` (``x`` if ``None``),
        ``key_valid: bool [B, T_k]``, ``kv``: precomputed :meth:`keys_values` -> ``[B, T_q, dim]``."""
        q = self.split_heads(self.to_q(x))
        k, v = kv if kv is not None else self.keys_values(x if context is None else context)
        mask = None if key_valid is None else key_valid[:, None, None, :]
        out = attend(q, k, v, mask)
        return self.to_out(out.transpose(1, 2).flatten(2))


class FeedForward(nn.Sequential):
    """``Linear -> GELU -> Linear`` with hidden width ``mlp_ratio * dim``."""

    def __init__(self, dim: int, mlp_ratio: float = 4.0) -> None:
        hidden = int(dim * mlp_ratio)
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))


class QueryBlock(nn.Module):
    """Pre-norm block: [self-attention over queries] -> cross-attention -> FFN.

    The building block of the visual-memory compressor (with self-attention),
    the dictionary encoder (without) and the transition predictor (with).

    Args:
        dim: query width.
        kv_dim: width of the attended tokens.
        heads: attention heads ``psi`` (``dim % heads == 0``).

    Keyword Args:
        self_attention: whether the queries first attend to each other.
        mlp_ratio: FFN expansion.

    Examples:
        >>> import torch
        >>> block = QueryBlock(32, 16, 4)
        >>> block(torch.randn(2, 3, 32), torch.randn(2, 9, 16)).shape
        torch.Size([2, 3, 32])
    """

    def __init__(self, dim: int, kv_dim: int, heads: int, *, self_attention: bool = True, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.self_norm = nn.LayerNorm(dim) if self_attention else None
        self.self_attn = Attention(dim, heads) if self_attention else None
        self.cross_norm = nn.LayerNorm(dim)
        self.context_norm = nn.LayerNorm(kv_dim)
        self.cross_attn = Attention(dim, heads, kv_dim=kv_dim)
        # narrow context (e.g. c_z-wide latents): under inference_mode, attend through Attention.absorbed
        self.absorb = kv_dim < dim
        self.ffn_norm = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, mlp_ratio)

    def forward(self, x: torch.Tensor, context: torch.Tensor, *, key_valid: torch.Tensor | None = None) -> torch.Tensor:
        """``x: [B, T_q, dim]``, ``context: [B, T_k, kv_dim]`` -> ``[B, T_q, dim]``."""
        return self.attend_context(self.attend_self(x), context, key_valid=key_valid)

    def attend_self(self, x: torch.Tensor) -> torch.Tensor:
        """The queries' residual self-attention (the identity without one): ``[B, T_q, dim]``."""
        return x if self.self_attn is None else x + self.self_attn(self.self_norm(x))

    def attend_context(self, x: torch.Tensor, context: torch.Tensor, *,
                       key_valid: torch.Tensor | None = None) -> torch.Tensor:
        """The residual cross-attention to ``context [B, T_k, kv_dim]``, then the FFN: ``[B, T_q, dim]``."""
        if key_valid is None and self.absorb and torch.is_inference_mode_enabled():
            # inference only (training keeps the plain path's numerics): same maths, fewer FLOPs
            x = x + self.cross_attn.absorbed(self.cross_norm(x), self.context_norm(context))
        else:
            x = x + self.cross_attn(self.cross_norm(x), self.context_norm(context), key_valid=key_valid)
        return x + self.ffn(self.ffn_norm(x))
