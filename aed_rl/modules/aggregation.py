"""History action aggregation (paper Sec. 3.2, Eq. 2).

The 32 past actions are grouped into ``V`` intervals of ``k = H_h / V`` steps,
aligned with the ``V`` history frames. Within an interval the arm dimensions
(delta commands) are summed, so the endpoint says how far the arm moved, and
the gripper dimensions keep the interval's last command, its terminal state:

    a_hat[j] = sum_{r=1..k} a[(j-1)k + r] * m  +  a[jk] * (1 - m)

App. H.2 compares three ways of turning the history into dictionary input
(:class:`AggregationMode`):

- ``AGG_TOK`` (the paper's): aggregate, then tokenize each endpoint;
- ``TOK_AGG``: keep each interval's ``k`` raw actions and tokenize them
  jointly (the embeddings are pooled afterwards by the dictionary);
- ``MLP``: aggregate, then encode the continuous endpoints with an MLP
  instead of a tokenizer and dictionary lookup.

The aggregator produces the input of the next stage in each mode:
``[..., V, d_f]`` endpoints for ``AGG_TOK`` and ``MLP``, ``[..., V, k, d_f]``
interval chunks for ``TOK_AGG``.
"""
from __future__ import annotations

import enum
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from aed_rl.keys import AGGREGATED_ACTION_KEY, HISTORY_ACTION_KEY
from aed_rl.modules._checks import check_positive_int

__all__ = ["AggregationMode", "HistoryActionAggregator", "aggregate_history", "split_intervals"]


class AggregationMode(str, enum.Enum):
    """How past actions become dictionary input (paper App. H.2)."""

    AGG_TOK = "agg_tok"
    TOK_AGG = "tok_agg"
    MLP = "mlp"


def _check(actions: torch.Tensor, arm_mask: torch.Tensor | None, intervals: int) -> None:
    if not isinstance(actions, torch.Tensor) or not actions.is_floating_point():
        raise TypeError(f"history actions must be a float tensor [..., H_h, d_f], got {type(actions).__name__}"
                        + (f" of dtype {actions.dtype}" if isinstance(actions, torch.Tensor) else ""))
    if actions.ndim < 2:
        raise ValueError(f"history actions must be [..., H_h, d_f], got shape {tuple(actions.shape)}")
    steps, dof = actions.shape[-2:]
    if intervals < 1 or steps % intervals:
        raise ValueError(
            f"history length H_h={steps} (shape {tuple(actions.shape)}) must be divisible by "
            f"the number of intervals V={intervals}"
        )
    if arm_mask is not None and tuple(arm_mask.shape) != (dof,):
        raise ValueError(f"arm_mask must have shape ({dof},) to match d_f, got {tuple(arm_mask.shape)}")
    if not torch.isfinite(actions).all():
        raise ValueError(f"history actions contain non-finite values (shape {tuple(actions.shape)})")


def split_intervals(actions: torch.Tensor, intervals: int) -> torch.Tensor:
    """``[..., H_h, d_f] -> [..., V, k, d_f]``: the raw actions of each interval."""
    _check(actions, None, intervals)
    *lead, steps, dof = actions.shape
    return actions.reshape(*lead, intervals, steps // intervals, dof)


def aggregate_history(actions: torch.Tensor, arm_mask: torch.Tensor | Sequence[bool], intervals: int) -> torch.Tensor:
    """Paper Eq. 2: past actions ``[..., H_h, d_f]`` to endpoints ``[..., V, d_f]``.

    Args:
        actions: past actions, oldest first, ``[..., H_h, d_f]``.
        arm_mask: ``bool [d_f]``, True on arm dimensions (summed), False on
            gripper dimensions (last command kept).
        intervals: ``V``; ``H_h`` must be a multiple of it.

    Examples:
        >>> import torch
        >>> a = torch.tensor([[1., 0.], [2., 1.], [3., -1.], [4., 1.]])  # (x, gripper)
        >>> aggregate_history(a, arm_mask=[True, False], intervals=2)
        tensor([[3., 1.],
                [7., 1.]])
    """
    arm_mask = torch.as_tensor(arm_mask, dtype=torch.bool, device=getattr(actions, "device", None))
    _check(actions, arm_mask, intervals)
    chunks = split_intervals(actions, intervals)
    return torch.where(arm_mask, chunks.sum(-2), chunks[..., -1, :])


class HistoryActionAggregator(TensorDictModuleBase):
    """TensorDictModule around :func:`aggregate_history` (paper Eq. 2).

    Args:
        arm_mask: ``bool [d_f]``, True on arm dimensions, False on gripper
            dimensions (Meta-World: ``[True, True, True, False]``).
        intervals: ``V``.

    Keyword Args:
        mode: an :class:`AggregationMode`; ``TOK_AGG`` writes the raw interval
            chunks ``[..., V, k, d_f]`` instead of endpoints.
        in_key: past actions ``[..., H_h, d_f]``. Defaults to
            ``HISTORY_ACTION_KEY``.
        out_key: defaults to ``AGGREGATED_ACTION_KEY``.

    Raises:
        ValueError: ``intervals`` not a positive int, an unknown ``mode``, an ``arm_mask`` not 1-D.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> agg = HistoryActionAggregator([True, True, True, False], intervals=8)
        >>> td = TensorDict({("history", "action"): torch.randn(5, 32, 4)}, batch_size=[5])
        >>> agg(td)["aed", "aggregated_action"].shape
        torch.Size([5, 8, 4])
    """

    def __init__(
        self,
        arm_mask: torch.Tensor | Sequence[bool],
        intervals: int,
        *,
        mode: AggregationMode | str = AggregationMode.AGG_TOK,
        in_key: NestedKey = HISTORY_ACTION_KEY,
        out_key: NestedKey = AGGREGATED_ACTION_KEY,
    ) -> None:
        intervals = check_positive_int("HistoryActionAggregator", "intervals", intervals)
        super().__init__()
        try:
            self.mode = AggregationMode(mode)
        except ValueError:
            raise ValueError(f"unknown aggregation mode {mode!r}; expected one of "
                             f"{[m.value for m in AggregationMode]}") from None
        self.register_buffer("arm_mask", torch.as_tensor(arm_mask, dtype=torch.bool))
        if self.arm_mask.ndim != 1:
            raise ValueError(f"arm_mask must be 1-D [d_f], got shape {tuple(self.arm_mask.shape)}")
        self.intervals = int(intervals)
        self.in_keys = [in_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get(self.in_keys[0], None)
        if actions is None:
            raise KeyError(f"HistoryActionAggregator: missing key {self.in_keys[0]!r} "
                           "(past actions [..., H_h, d_f])")
        if self.mode is AggregationMode.TOK_AGG:
            _check(actions, self.arm_mask, self.intervals)
            out = split_intervals(actions, self.intervals)
        else:
            out = aggregate_history(actions, self.arm_mask, self.intervals)
        tensordict.set(self.out_keys[0], out)
        return tensordict
