"""Min–max action scaling to [-1, 1] (the paper's normalisation), and its inverse."""
from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["MinMaxNormalizer", "DEFAULT_SCALE_FLOOR"]

#: Smallest ``max - min`` used for scaling: a constant dimension maps to -1
#: instead of dividing by zero.
DEFAULT_SCALE_FLOOR = 1e-4


class MinMaxNormalizer:
    """``x -> 2 (x - min) / max(max - min, floor) - 1`` per dimension, and back.

    Args:
        minimum: per-dimension minimum ``(d,)``.
        maximum: per-dimension maximum ``(d,)``.

    Keyword Args:
        scale_floor: lower bound on ``max - min`` (default :data:`DEFAULT_SCALE_FLOOR`).

    Examples:
        >>> import torch
        >>> norm = MinMaxNormalizer([0.0, -2.0], [1.0, 2.0])
        >>> norm.normalize(torch.tensor([[0.5, 2.0]]))
        tensor([[0., 1.]])
        >>> norm.unnormalize(torch.tensor([[0.0, 1.0]]))
        tensor([[0.5000, 2.0000]])
    """

    def __init__(
        self,
        minimum: Sequence[float] | torch.Tensor,
        maximum: Sequence[float] | torch.Tensor,
        *,
        scale_floor: float = DEFAULT_SCALE_FLOOR,
    ) -> None:
        self.minimum = torch.as_tensor(minimum, dtype=torch.float32)
        self.maximum = torch.as_tensor(maximum, dtype=torch.float32)
        if self.minimum.ndim != 1 or self.minimum.shape != self.maximum.shape:
            raise ValueError(
                f"MinMaxNormalizer: minimum and maximum must be 1-D of one length, got "
                f"{tuple(self.minimum.shape)} and {tuple(self.maximum.shape)}"
            )
        if bool((self.maximum < self.minimum).any()):
            raise ValueError(f"MinMaxNormalizer: maximum {self.maximum.tolist()} below minimum {self.minimum.tolist()}")
        if not scale_floor > 0:
            raise ValueError(f"MinMaxNormalizer: scale_floor must be > 0, got {scale_floor}")
        self.scale = (self.maximum - self.minimum).clamp_min(scale_floor)

    @classmethod
    def from_data(cls, x: torch.Tensor, *, scale_floor: float = DEFAULT_SCALE_FLOOR) -> "MinMaxNormalizer":
        """Statistics of ``x`` ``(N, d)`` over its first dimension."""
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"MinMaxNormalizer.from_data: expected a non-empty (N, d) tensor, got {tuple(x.shape)}")
        return cls(x.amin(0), x.amax(0), scale_floor=scale_floor)

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1:] != self.minimum.shape:
            raise ValueError(f"MinMaxNormalizer: expected (..., {self.minimum.numel()}), got {tuple(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Raw ``(..., d)`` -> [-1, 1] ``(..., d)``."""
        self._check(x)
        return (x - self.minimum) / self.scale * 2 - 1

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """[-1, 1] ``(..., d)`` -> raw ``(..., d)`` (the inverse of :meth:`normalize`)."""
        self._check(x)
        return (x + 1) / 2 * self.scale + self.minimum
