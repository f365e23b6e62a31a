"""The shifted flow-time schedule, shared by training (:mod:`aed_rl.objectives.flow_time`) and inference
(:class:`~aed_rl.modules.FlowMatchingSampler`).

One time convention throughout (paper Eq. 1): ``x^tau = (1 - tau) x + tau eps``, so ``tau = 0`` is data
and ``tau = 1`` is noise. The shift ``s`` maps a uniform ``u`` to ``tau = s u / (1 + (s - 1) u)``
(Fast-WAM: ``s = 5``); ``s > 1`` spends more of the flow time near noise, ``s = 1`` is the identity.
"""
from __future__ import annotations

import torch

__all__ = ["shift_tau", "tau_grid"]


def shift_tau(u: torch.Tensor, shift: float) -> torch.Tensor:
    """Shifted flow time ``tau = s u / (1 + (s - 1) u)`` (``u`` in ``[0, 1]``), of the shape of ``u``.

    Examples:
        >>> shift_tau(torch.tensor([0.0, 0.5, 1.0]), 5.0)
        tensor([0.0000, 0.8333, 1.0000])
    """
    return shift * u / (1 + (shift - 1) * u)


def tau_grid(steps: int, shift: float) -> torch.Tensor:
    """``[K+1]`` flow times from 1 down to 0: the shifted image of a uniform grid of ``K = steps`` Euler steps.

    Examples:
        >>> tau_grid(2, 1.0)
        tensor([1.0000, 0.5000, 0.0000])
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"tau_grid: steps must be a positive int, got {steps!r}")
    return shift_tau(torch.linspace(1.0, 0.0, steps + 1), shift)
