"""Work that depends on a module's weights alone, done once per weights at inference.

Some of what a chunk computes does not depend on the observation: the time embedding at ``tau = 0`` (the clean
first frame, the clean prefix) and the visual memory's learned queries through their first self-attention.
At batch 1 on a CPU each is a few small ops, paid on every chunk. :class:`WeightCache` keeps such a value
while ``torch.inference_mode`` is on and the weights it was computed from are unchanged; with gradients on it
computes afresh (training keeps its graph and its numerics).
"""
from __future__ import annotations

from typing import Callable, Iterable

import torch

__all__ = ["WeightCache"]


class WeightCache:
    """One tensor (or tuple of tensors) computed from ``weights`` alone, recomputed when any of them changes.

    The key is each weight's storage address and version counter (plus device and dtype): an optimiser step
    and ``load_state_dict`` write in place and bump the version; ``.to()`` and ``.half()`` move the data.
    Outside ``torch.inference_mode``, and for weights created under it (inference tensors keep no version
    counter), :meth:`get` calls ``compute`` every time and keeps nothing.

    Examples:
        >>> import torch
        >>> layer, cache = torch.nn.Linear(2, 2), WeightCache()
        >>> with torch.inference_mode():
        ...     first = cache.get(layer.parameters(), lambda: layer(torch.ones(2)))
        ...     cache.get(layer.parameters(), lambda: layer(torch.ones(2))) is first
        True
        >>> with torch.no_grad():
        ...     _ = layer.bias.add_(1.0)
        >>> with torch.inference_mode():
        ...     cache.get(layer.parameters(), lambda: layer(torch.ones(2))) is first
        False
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._value = None

    def get(self, weights: Iterable[torch.Tensor], compute: Callable[[], object]):
        weights = list(weights)
        if not torch.is_inference_mode_enabled() or any(w.is_inference() for w in weights):
            return compute()  # weights made under inference mode have no version counter to watch
        key = tuple((w.device, w.dtype, w.data_ptr(), w._version) for w in weights)
        if key != self._key:
            self._value, self._key = compute(), key
        return self._value

    def __deepcopy__(self, memo: dict) -> "WeightCache":
        return WeightCache()  # a copied module (an EMA's) has weights of its own
