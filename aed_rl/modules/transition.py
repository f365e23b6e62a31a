"""Transition predictor ``G`` of the motion-aware transition loss (paper Eq. 7)."""
from __future__ import annotations

import torch
from torch import nn

from aed_rl.modules._checks import check_positive_int, check_shape
from aed_rl.modules._init import position_table, redraw_
from aed_rl.modules.attention import QueryBlock

__all__ = ["TransitionPredictor", "TRANSITION_INPUTS"]

#: ``AEDWorldActionModel``'s ``transition_inputs`` switch: whether ``G`` reads learned positions and projects
#: the action hidden states (``"reference"``: the reference code's predictor) or not (``"paper"``).
TRANSITION_INPUTS = {"paper": False, "reference": True}


class TransitionPredictor(nn.Module):
    """``Delta h_hat = G(h_t', u_t'^Delta)``.

    ``blocks`` x (self-attention over the start-frame feature tokens ->
    cross-attention to the action hidden states, padded ones masked out ->
    FFN), at width ``hidden_dim``, then a linear head back to ``d_z``.

    With ``positions = (B_z, H)`` it reads its inputs as the reference code's predictor does: learned
    positions ``[B_z, d_a]`` added to the embedded feature tokens, and the action hidden states projected
    (LayerNorm, Linear(d_a, 2 d_a), GELU, Linear(2 d_a, d_a), LayerNorm) plus a learned position ``[H, d_a]``
    of each action's step in the chunk (:attr:`reads_positions`: the MT loss passes them).

    Args:
        feature_dim: ``d_z`` of the frozen target features ``h``.
        hidden_dim: ``d_a``, the action expert's width (``u``).
        heads: attention heads (divides ``hidden_dim``).
        blocks: paper 3.

    Keyword Args:
        mlp_ratio: FFN expansion.
        positions: ``(B_z, H)``, the feature tokens and chunk steps that get learned positions (``None``:
            neither, the paper's ``G``).

    Examples:
        >>> import torch
        >>> g = TransitionPredictor(feature_dim=16, hidden_dim=32, heads=2, blocks=3)
        >>> h, u = torch.randn(5, 6, 16), torch.randn(5, 8, 32)
        >>> valid = torch.arange(8) < torch.tensor([[2], [4], [8], [1], [6]])
        >>> g(h, u, valid).shape
        torch.Size([5, 6, 16])
    """

    def __init__(self, *, feature_dim: int, hidden_dim: int, heads: int, blocks: int = 3, mlp_ratio: float = 4.0,
                 positions: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.feature_dim, self.hidden_dim = feature_dim, hidden_dim
        self.embed = nn.Linear(feature_dim, hidden_dim)
        self.blocks = nn.ModuleList(QueryBlock(hidden_dim, hidden_dim, heads, mlp_ratio=mlp_ratio) for _ in range(blocks))
        self.norm = nn.LayerNorm(hidden_dim)
        self.head = nn.Linear(hidden_dim, feature_dim)
        self.reads_positions = positions is not None
        if self.reads_positions:
            feature_tokens, steps = (check_positive_int("TransitionPredictor", name, value)
                                     for name, value in zip(("positions[0]", "positions[1]"), positions))
            self.feature_positions = nn.Parameter(position_table(feature_tokens, hidden_dim))
            self.action_positions = nn.Parameter(position_table(steps, hidden_dim))
            self.action_projection = nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, 2 * hidden_dim),
                                                   nn.GELU(), nn.Linear(2 * hidden_dim, hidden_dim),
                                                   nn.LayerNorm(hidden_dim))

    def reset_parameters(self) -> None:
        """Re-draw the learned positions (the layers reset themselves)."""
        if self.reads_positions:
            redraw_(self.feature_positions, position_table(*self.feature_positions.shape))
            redraw_(self.action_positions, position_table(*self.action_positions.shape))

    def forward(self, h: torch.Tensor, u: torch.Tensor, u_valid: torch.Tensor,
                positions: torch.Tensor | None = None) -> torch.Tensor:
        """``h: [N, B_z, d_z]``, ``u: [N, S, d_a]``, ``u_valid: bool [N, S]`` -> ``delta_h_hat: [N, B_z, d_z]``;
        ``positions: long [N, S]``, each action's step in the chunk (read with ``positions`` set at
        construction; default ``0 .. S-1``)."""
        check_shape("h", h, (None, None, self.feature_dim))
        check_shape("u", u, (h.shape[0], None, self.hidden_dim))
        check_shape("u_valid", u_valid, tuple(u.shape[:2]))
        x = self.embed(h)
        if self.reads_positions:
            if h.shape[1] > len(self.feature_positions) or u.shape[1] > len(self.action_positions):
                raise ValueError(f"TransitionPredictor: {h.shape[1]} feature tokens and {u.shape[1]} actions; it has "
                                 f"positions for {len(self.feature_positions)} and {len(self.action_positions)}")
            steps = torch.arange(u.shape[1], device=u.device).expand(u.shape[:2]) if positions is None else positions
            check_shape("positions", steps, tuple(u.shape[:2]))
            x = x + self.feature_positions[: h.shape[1]]
            u = self.action_projection(u) + self.action_positions[steps]
        for block in self.blocks:
            x = block(x, u, key_valid=u_valid.bool())
        return self.head(self.norm(x))
