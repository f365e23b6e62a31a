"""Flow time: the shifted-uniform schedule and an optional per-time loss weight.

One time convention throughout (paper Eq. 1): ``x^tau = (1 - tau) x + tau eps``,
so ``tau = 0`` is data and ``tau = 1`` is noise.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from aed_rl.flow_schedule import shift_tau  # the one definition, shared with inference

__all__ = ["sample_flow_time", "GaussianTimeWeight"]


def sample_flow_time(
    shape: torch.Size | tuple[int, ...],
    *,
    shift: float = 5.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Draw flow times ``tau`` of ``shape`` from the shifted-uniform schedule.

    Args:
        shape: output shape, e.g. the batch shape ``(B,)``.

    Keyword Args:
        shift: schedule shift ``s`` (Fast-WAM: 5): ``tau = s u / (1 + (s - 1) u)``
            with ``u ~ U(0, 1)``; ``s > 1`` favours noisy times, ``1.0`` is plain U(0, 1).
        device, dtype: of the output.
        generator: optional random generator.

    Returns:
        ``tau`` of ``shape``, in [0, 1).

    Examples:
        >>> import torch
        >>> tau = sample_flow_time((10_000,), shift=5.0, generator=torch.Generator().manual_seed(0))
        >>> bool((tau.median() - 5 * 0.5 / 3).abs() < 0.02)  # median = s/2 / (1 + (s-1)/2)
        True
    """
    if shift <= 0:
        raise ValueError(f"sample_flow_time: shift must be > 0, got {shift}")
    u = torch.rand(shape, device=device, dtype=dtype, generator=generator)
    return shift_tau(u, shift)


class GaussianTimeWeight(nn.Module):
    """Per-time loss weight ``w(tau)``: a Gaussian bump with mean 1 under the schedule.

    ``w(tau) = (b(tau) - m) / Z`` with the bump ``b(tau) = exp(-(tau - c)^2 / (2 sigma^2))``, ``m = 0``
    (or, ``subtract_minimum``, the bump's minimum over ``[0, 1]``) and
    ``Z = E_{tau ~ schedule}[b(tau) - m]``, so weighting rescales the loss across flow times without
    changing its overall scale (``E[w(tau)] = 1``). ``Z`` is a midpoint rule over the uniform variable
    ``u`` of the shifted schedule, exact to ~1e-7 at the default resolution.

    With ``subtract_minimum`` and the defaults (``c = sigma = 0.5``, shift 5) this is the training weight of
    the Fast-WAM reference code, on by default there and absent from the paper: ``w(0) = w(1) = 0``,
    ``w(0.5) = 2.076``; the noisiest times (``tau > 0.9``) are 35.7 % of the samples and 10.1 % of the
    weighted loss.

    Args:
        center: ``c``, the flow time with the largest weight.
        width: ``sigma``.

    Keyword Args:
        shift: the schedule's shift ``s`` (must match the loss's sampler).
        subtract_minimum: subtract the bump's minimum over ``[0, 1]`` (the weight is 0 there).
        quadrature_points: midpoint-rule resolution of ``Z``.

    Examples:
        >>> import torch
        >>> weight = GaussianTimeWeight(center=0.5, width=0.25, shift=5.0)
        >>> tau = sample_flow_time((200_000,), shift=5.0, generator=torch.Generator().manual_seed(0))
        >>> bool((weight(tau).mean() - 1).abs() < 0.01)
        True
        >>> bool(weight(torch.tensor(0.5)) > weight(torch.tensor(0.95)))
        True
        >>> reference = GaussianTimeWeight(subtract_minimum=True)
        >>> [round(float(reference(torch.tensor(t))), 3) for t in (0.0, 0.5, 1.0)]
        [0.0, 2.076, 0.0]
    """

    def __init__(
        self, center: float = 0.5, width: float = 0.5, *, shift: float = 5.0, subtract_minimum: bool = False,
        quadrature_points: int = 4096,
    ) -> None:
        super().__init__()
        if not 0.0 <= center <= 1.0:
            raise ValueError(f"GaussianTimeWeight: center must be in [0, 1], got {center}")
        if width <= 0 or not math.isfinite(width):
            raise ValueError(f"GaussianTimeWeight: width must be a positive finite float, got {width}")
        if shift <= 0:
            raise ValueError(f"GaussianTimeWeight: shift must be > 0, got {shift}")
        self.center = float(center)
        self.width = float(width)
        self.shift = float(shift)
        self.subtract_minimum = bool(subtract_minimum)
        # the bump falls off both sides of its centre: its minimum over [0, 1] is at an end
        ends = self._bump(torch.tensor([0.0, 1.0], dtype=torch.float64))
        self.minimum = float(ends.min()) if self.subtract_minimum else 0.0
        u = (torch.arange(quadrature_points, dtype=torch.float64) + 0.5) / quadrature_points
        self.normaliser = float(self._bump(shift_tau(u, self.shift)).mean()) - self.minimum

    def _bump(self, tau: torch.Tensor) -> torch.Tensor:
        return torch.exp(-((tau - self.center) ** 2) / (2 * self.width**2))

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        """Weights of the same shape as ``tau``."""
        return (self._bump(tau) - self.minimum) / self.normaliser

    def extra_repr(self) -> str:
        return f"center={self.center}, width={self.width}, shift={self.shift}, subtract_minimum={self.subtract_minimum}"
