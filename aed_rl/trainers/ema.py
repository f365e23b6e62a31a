"""Exponential moving average of the world model's weights, the copy that is deployed.

Flow-matching and diffusion policies roll out markedly better from an EMA of
their weights than from the last iterate (Diffusion Policy, Chi et al. 2023);
the paper leaves it out; 0.999 is the usual decay of such recipes.
Built on ``torch.optim.swa_utils.AveragedModel``; the decay is warmed up as
``min(decay, (1 + n) / (10 + n))`` after ``n`` updates, so the average is not
dominated by the random initial weights in short runs.
"""
from __future__ import annotations

import torch
from torch.optim.swa_utils import AveragedModel

__all__ = ["make_ema", "ema_decay_at"]


def ema_decay_at(decay: float, updates: int) -> float:
    """The decay used for the update after ``updates`` earlier ones.

    Examples:
        >>> ema_decay_at(0.999, 0), ema_decay_at(0.999, 10), ema_decay_at(0.999, 10**6)
        (0.1, 0.55, 0.999)
    """
    return min(decay, (1 + updates) / (10 + updates))


def make_ema(model: torch.nn.Module, decay: float) -> AveragedModel:
    """An ``AveragedModel`` of ``model``'s parameters; call ``ema.update_parameters(model)`` after each step.

    The first update copies the weights; the ``n``-th (``n >= 1``) sets
    ``ema = d_n * ema + (1 - d_n) * weights`` with ``d_n = ema_decay_at(decay, n)``.
    Buffers (fixed positional tables) are copied at construction, not averaged.
    """
    if not 0 < decay < 1:
        raise ValueError(f"EMA decay must lie in (0, 1), got {decay}")

    def update(ema_params: list[torch.Tensor], params: list[torch.Tensor], updates: torch.Tensor) -> None:
        torch._foreach_lerp_(ema_params, params, 1.0 - ema_decay_at(decay, int(updates)))

    return AveragedModel(model, multi_avg_fn=update, use_buffers=False).requires_grad_(False)
