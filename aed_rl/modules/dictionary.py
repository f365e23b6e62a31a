"""The Action Experience Dictionary: FAST ids -> pooled embeddings ``f*`` (paper Eqs. 3-4)."""
from __future__ import annotations

import torch
from torch import nn

from aed_rl.modules._checks import check_positive_int, check_shape
from aed_rl.modules._init import position_table, redraw_

__all__ = ["ActionExperienceDictionary", "PROJECTIONS"]

#: Where the dictionary's learned projection sits: after the pooling (this project's reading of Eq. 3) or on
#: every retrieved row before it (the reference code's).
PROJECTIONS = ("pooled", "per_token")


class ActionExperienceDictionary(nn.Module):
    """Learnable dictionary ``D in R^{N x d_a}`` plus a PAD row at index ``N``.

    Implements ``f_j = p_j + W mean_{l valid} D(zeta_j[l])`` (paper Eq. 3, with
    a learned projection ``W`` after the pooling: docs/design.md, "Dictionary") and stacks
    ``f* = [f_1 .. f_V]`` (Eq. 4). ``projection="per_token"`` projects every retrieved row before the
    pooling instead, as the reference code does (App. F.1: "lookup and projection, followed by mean
    pooling"): ``f_j = p_j + mean_{l valid} P(D(zeta_j[l]))``, ``P`` each row through LayerNorm,
    Linear(d_a, 2 d_a), GELU, Linear(2 d_a, d_a), LayerNorm.
    The mean runs over the *valid* ids of an interval only; an interval with
    none pools to zeros (then ``f_j = W(0) + p_j``), never NaN. The PAD row is
    ``nn.Embedding``'s ``padding_idx`` and is masked out, so it gets no gradient.

    The Tok->Agg ablation (App. H.2) needs nothing different: it feeds ids of
    jointly tokenized ``k``-action intervals with the same shapes.

    Use it in a TensorDict pipeline as
    ``TensorDictModule(dictionary, in_keys=[TOKEN_IDS_KEY, TOKEN_MASK_KEY],
    out_keys=[ACTION_EMBEDDING_KEY])``.

    Args:
        num_entries: valid entries ``N`` (the tokenizer's ``vocab_size``).
        dim: embedding width ``d_a``.
        intervals: history intervals ``V`` (rows of the positional table ``p``).

    Keyword Args:
        projection: one of :data:`PROJECTIONS`: ``"pooled"`` (``W`` after the mean) or ``"per_token"``
            (``P`` on every row, then the mean).

    Raises:
        ValueError: a size that is not a positive int; an unknown ``projection``.

    Examples:
        >>> import torch
        >>> aed = ActionExperienceDictionary(num_entries=64, dim=32, intervals=4)
        >>> ids = torch.randint(0, 64, (2, 4, 8))
        >>> mask = torch.rand(2, 4, 8) > 0.3
        >>> aed(ids, mask).shape
        torch.Size([2, 4, 32])
    """

    def __init__(self, num_entries: int, dim: int, intervals: int, *, projection: str = "pooled") -> None:
        num_entries, dim, intervals = (check_positive_int("ActionExperienceDictionary", name, value) for name, value
                                       in (("num_entries", num_entries), ("dim", dim), ("intervals", intervals)))
        if projection not in PROJECTIONS:
            raise ValueError(f"ActionExperienceDictionary: projection={projection!r}; expected one of {PROJECTIONS}")
        super().__init__()
        self.num_entries, self.dim, self.intervals, self.projection = num_entries, dim, intervals, projection
        self.table = nn.Embedding(num_entries + 1, dim, padding_idx=num_entries)
        self._init_table()
        if projection == "pooled":
            self.proj = nn.Linear(dim, dim)
        else:
            self.proj = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim),
                                      nn.LayerNorm(dim))
        self.position = nn.Parameter(position_table(intervals, dim))

    def _init_table(self) -> None:
        """Rows ``N(0, 1/d_a)``, the PAD row zero."""
        nn.init.normal_(self.table.weight, std=self.dim**-0.5)
        with torch.no_grad():
            self.table.weight[self.num_entries].zero_()

    def reset_parameters(self) -> None:
        """Re-draw the table and ``p`` (after ``nn.Embedding``'s own reset, which this overrides)."""
        self._init_table()
        redraw_(self.position, position_table(*self.position.shape))

    @property
    def pad_id(self) -> int:
        """Index of the PAD row (``N``)."""
        return self.num_entries

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``ids: long [*B, V, M]``, ``mask: bool [*B, V, M]`` -> ``f_star: [*B, V, d_a]``."""
        if ids.dtype not in (torch.int64, torch.int32):
            raise TypeError(f"token ids: expected an integer tensor, got {ids.dtype}")
        check_shape("token ids", ids, (*ids.shape[:-2], self.intervals, None))
        check_shape("token mask", mask, tuple(ids.shape))
        if ids.device.type != "meta" and ids.numel() and (int(ids.min()) < 0 or int(ids.max()) > self.pad_id):
            raise ValueError(
                f"token ids: values must lie in [0, {self.num_entries}] (valid ids 0..{self.num_entries - 1}, "
                f"PAD {self.pad_id}); got min {int(ids.min())}, max {int(ids.max())}"
            )
        valid = mask.bool() & (ids != self.pad_id)
        ids = ids.long().masked_fill(~valid, self.pad_id)
        rows = self.table(ids)
        if self.projection == "per_token":
            rows = self.proj(rows)
        count = valid.sum(-1, keepdim=True).clamp_min(1)
        pooled = (rows * valid.unsqueeze(-1)).sum(-2) / count
        return (self.proj(pooled) if self.projection == "pooled" else pooled) + self.position
