"""What TorchRL's ``LossModule`` contracts ask of the aed_rl losses, written once for all of them."""
from __future__ import annotations

from contextlib import nullcontext
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from aed_rl.modules import reinitialize

__all__ = ["AEDLossModule", "REDUCTIONS"]

#: TorchRL's reductions (``torchrl.objectives.utils._reduce``).
REDUCTIONS = ("none", "mean", "sum")


class AEDLossModule(LossModule):
    """A ``LossModule`` honouring TorchRL's generic loss contracts.

    - ``reduction`` (``"none"`` | ``"mean"`` | ``"sum"``): how the trained
      ``loss_*`` entries reduce their elements, as TorchRL's masked
      reduction does (``LossModule._reduce_loss`` with a mask read from the
      input): ``"mean"`` sums over the valid elements and divides by their
      count (0 when none is valid), ``"sum"`` sums, ``"none"`` keeps the
      elements (zeros where invalid) with the input's batch shape in front.
      Metrics stay scalar means.
    - the loss mask: :attr:`loss_mask_key` (``"auto"``: ``("collector",
      "mask")`` and ``"shifted_valid"``, ANDed) names per-sample ``bool
      [*B]`` (or ``[*B, 1]``) entries; a masked sample contributes nothing.
    - any batch size (``[]``, ``[B]``, ``[2, 3]``): the loss is that of the
      batch flattened to ``[B]``.
    - ``select_out_keys`` / ``reset_out_keys`` pick the output entries (also
      when optional inputs are absent, where tensordict's own hook fails).
    - ``reset_parameters_recursive`` re-draws every learned tensor of every
      network (:func:`~aed_rl.modules.reinitialize`), the sub-losses' too
      (TorchRL's among them: its own reset misses e.g.
      ``nn.MultiheadAttention``'s projections).

    Keyword Args:
        reduction (str): see above. Default ``"mean"``.

    Raises:
        ValueError: an unknown ``reduction``; (at ``forward``) a loss mask that
            is not ``bool`` per sample.
    """

    def __init__(self, *, reduction: Literal["none", "mean", "sum"] = "mean") -> None:
        if reduction not in REDUCTIONS:
            raise ValueError(f"{type(self).__name__}: reduction must be one of {REDUCTIONS}, got {reduction!r}")
        super().__init__()
        self.reduction = reduction
        self._selected_out_keys: list[NestedKey] | None = None
        self.register_forward_hook(_keep_selected_out_keys)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    # -- out_keys ---------------------------------------------------------------------------------
    def _default_out_keys(self) -> list[NestedKey]:
        """Every entry ``forward`` writes."""
        raise NotImplementedError

    @property
    def out_keys(self) -> list[NestedKey]:
        return self._default_out_keys() if self._selected_out_keys is None else self._selected_out_keys

    @out_keys.setter
    def out_keys(self, value: list[NestedKey]) -> None:
        self.select_out_keys(*value)

    def select_out_keys(self, *out_keys: NestedKey) -> AEDLossModule:
        """Write only ``out_keys`` (a subset of :attr:`out_keys`) from now on; returns the loss."""
        unknown = [key for key in out_keys if key not in self._default_out_keys()]
        if unknown:
            raise ValueError(f"{type(self).__name__}: cannot select {unknown}; its out_keys are {self._default_out_keys()}")
        self._selected_out_keys = list(out_keys)
        return self

    def reset_out_keys(self) -> AEDLossModule:
        """Write every entry again; returns the loss."""
        self._selected_out_keys = None
        return self

    # -- parameters -------------------------------------------------------------------------------
    def reset_parameters_recursive(self) -> None:
        """Re-draw every learned tensor of this loss's networks and of its sub-losses'."""
        for loss in self.modules():
            if not isinstance(loss, LossModule):
                continue
            for name, network in list(vars(loss).items()):  # TorchRL keeps the networks out of _modules
                if isinstance(network, nn.Module):
                    params = loss._modules.get(f"{name}_params")
                    with nullcontext() if params is None else params.to_module(network, preserve_module_state=False):
                        reinitialize(network)

    # -- batch, mask and reduction ----------------------------------------------------------------
    @staticmethod
    def _flat(tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict`` with its batch dims flattened to one ``[B]`` (itself when already 1-D)."""
        return tensordict if tensordict.batch_dims == 1 else tensordict.reshape(-1)

    def _sample_mask(self, flat: TensorDictBase) -> torch.Tensor | None:
        """``bool [B]``: the samples of ``flat`` (batch ``[B]``) the loss mask keeps; ``None`` if none is given."""
        keep = None
        for key in self._loss_mask_keys():
            mask = flat.get(key, None)
            if mask is None:
                continue
            if mask.dtype != torch.bool or tuple(mask.shape) not in (tuple(flat.batch_size), (*flat.batch_size, 1)):
                raise ValueError(
                    f"{type(self).__name__}: the loss mask {key!r} must be bool [*B] or [*B, 1] (one flag per "
                    f"sample), got {mask.dtype} {list(mask.shape)} on the flattened batch {list(flat.batch_size)}"
                )
            mask = mask.reshape(flat.batch_size)
            keep = mask if keep is None else keep & mask
        return keep

    def _reduce(self, loss: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Reduce ``loss`` (already zero wherever ``valid``, same shape, is False) by ``self.reduction``."""
        if self.reduction == "mean":
            return loss.sum() / valid.sum().clamp_min(1)
        if self.reduction == "sum":
            return loss.sum()
        return loss


def _keep_selected_out_keys(loss: AEDLossModule, args, output: TensorDictBase) -> TensorDictBase | None:
    """Forward hook: drop the entries ``select_out_keys`` left out."""
    return None if loss._selected_out_keys is None else output.select(*loss._selected_out_keys)
