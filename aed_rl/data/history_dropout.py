"""History dropout: train some windows as if the episode had just begun.

Imitation from action history invites the copycat shortcut: on demonstrations
the past actions predict the next ones, so the policy learns to continue them
rather than to read the scene, and in closed loop the history is its own
(de Haan et al., "Causal Confusion in Imitation Learning", NeurIPS 2019; Wen
et al., "Fighting Copycat Agents in Behavioral Cloning from Observation
Histories", NeurIPS 2020). Replacing the action history of a random fraction
of the training windows by the *empty* history forces those windows to be
predicted from the frames, state and instruction alone. The empty history is
what every episode's first step holds (no past actions: zeros, hence the same
dictionary input everywhere), so the model sees nothing at training time that
it does not also see when deployed.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

__all__ = ["HistoryDropout"]


class HistoryDropout(Transform):
    """Replay-buffer transform: each window's action history becomes the empty one with ``probability``.

    Append it after :class:`~aed_rl.data.WindowTransform` (a ``Compose``); the
    window's frames, state, instruction and targets are left as they are.

    Args:
        empty: the empty history by the key the model reads it under, one
            window's worth, e.g. ``TOKEN_IDS_KEY`` and ``TOKEN_MASK_KEY``
            ``[V, M]`` (or ``AGGREGATED_ACTION_KEY`` ``[V, d_f]``): the values of
            an episode's first step.
        probability: chance that a window's history is dropped, in ``[0, 1]``.

    Draws from the global torch RNG (a seeded run stays reproducible).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> drop = HistoryDropout({"ids": torch.zeros(2, 3, dtype=torch.long)}, probability=1.0)
        >>> drop(TensorDict({"ids": torch.ones(4, 2, 3, dtype=torch.long)}, [4]))["ids"].sum().item()
        0
    """

    def __init__(self, empty: dict[NestedKey, torch.Tensor], probability: float) -> None:
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"HistoryDropout: probability must lie in [0, 1], got {probability}")
        if not empty:
            raise ValueError("HistoryDropout: empty names no history key to drop")
        super().__init__(in_keys=list(empty), out_keys=list(empty))
        self.empty = dict(empty)
        self.probability = probability

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        dropped = torch.rand(tensordict.batch_size) < self.probability  # [*B]
        for key, empty in self.empty.items():
            value = tensordict.get(key)
            if value.shape[dropped.ndim:] != empty.shape:
                raise ValueError(f"HistoryDropout: {key!r} has per-window shape {tuple(value.shape[dropped.ndim:])}; "
                                 f"the empty history is {tuple(empty.shape)}")
            mask = dropped.reshape(*dropped.shape, *([1] * empty.ndim))
            tensordict.set(key, torch.where(mask, empty.to(value), value))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(next_tensordict)
