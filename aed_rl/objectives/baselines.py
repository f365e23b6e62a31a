"""TorchRL's ACT and diffusion losses on aed_rl training windows.

``ACTLoss`` and ``DiffusionBCLoss`` read one flat observation vector (and
``DiffusionBCLoss`` a flat action), which a window does not hold, and
``ACTLoss`` returns detached logging copies under ``loss_*`` names, which
:func:`~aed_rl.objectives.total_loss` would add to the trained loss.
:class:`FlatInputLoss` adapts both: it writes the flat inputs into the batch
with a TensorDictModule, runs the TorchRL loss unchanged, and renames the
logging copies. Neither TorchRL loss masks padded chunk steps: past an
episode's end the window repeats the last action (:class:`~aed_rl.data.WindowSampler`),
and that is what these baselines learn to output there. Whole samples are
masked: :class:`FlatInputLoss` runs the TorchRL loss on the samples the loss
mask keeps (TorchRL's two read none), on any batch size.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import DiffusionActor
from torchrl.objectives import ACTLoss, DiffusionBCLoss, LossModule

from aed_rl import keys
from aed_rl.modules import FlatObservation
from aed_rl.objectives.common import AEDLossModule

__all__ = ["FlatInputLoss", "make_act_loss", "make_diffusion_loss"]


class FlatInputLoss(AEDLossModule):
    """Run ``inputs`` on the batch, then ``loss``; rename ``loss``'s untrained ``loss_*`` entries.

    The batch is flattened to ``[B]`` and cut to the samples the loss mask
    (:attr:`loss_mask_key`) keeps before ``loss`` sees it; under ``loss``'s
    ``reduction="none"`` its per-sample outputs come back in the input's batch
    shape, zero for the masked samples. ``reduction`` is ``loss``'s.

    Args:
        loss (LossModule): the TorchRL loss, its keys set to where ``inputs`` writes.
        inputs (TensorDictModuleBase): writes the loss's inputs into (a shallow copy of) the batch.

    Keyword Args:
        metrics (Mapping[str, str]): ``loss`` output names of detached logging copies -> their new names.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys
        >>> from aed_rl.modules import FlatObservation, make_act_actor
        >>> flat = FlatObservation(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=4)
        >>> loss = make_act_loss(make_act_actor(observation_dim=flat.dim, action_dim=4, horizon=8, model_dim=32,
        ...     heads=2, layers=1), flat)
        >>> batch = TensorDict({keys.CURRENT_LATENT_KEY: torch.randn(2, 6, 8), keys.STATE_KEY: torch.randn(2, 5),
        ...     keys.INSTRUCTION_EMBEDDING_KEY: torch.randn(2, 3, 4), keys.ACTION_CHUNK_KEY: torch.randn(2, 8, 4)}, [2])
        >>> out = loss(batch)
        >>> sorted(out.keys())
        ['act_kl', 'act_reconstruction_l1', 'loss_act']
        >>> out["loss_act"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """No keys of its own: the wrapped loss has them."""

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, loss: LossModule, inputs: TensorDictModuleBase, *,
                 metrics: Mapping[str, str] | None = None) -> None:
        if not isinstance(loss, LossModule):
            raise TypeError(f"FlatInputLoss: loss must be a LossModule, got {type(loss).__name__}")
        metrics = dict(metrics or {})
        bad = [name for name in metrics.values() if name.startswith("loss_")]
        if bad:
            raise ValueError(f"FlatInputLoss: metrics are renamed away from 'loss_*', got {bad}")
        super().__init__(reduction=getattr(loss, "reduction", "mean"))
        self.loss, self.inputs, self.metrics = loss, inputs, metrics

    @property
    def in_keys(self) -> list[NestedKey]:
        written = set(self.inputs.out_keys)
        return list(dict.fromkeys([*self.inputs.in_keys, *(k for k in self.loss.in_keys if k not in written)]))

    def _default_out_keys(self) -> list[str]:
        return [self.metrics.get(name, name) for name in self.loss.out_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        flat = self._flat(tensordict)
        keep = self._sample_mask(flat)
        out = self.loss(self.inputs((flat if keep is None else flat[keep]).copy()))
        for old, new in self.metrics.items():
            out.rename_key_(old, new)
        if self.reduction == "none":  # per-sample entries back in the input's batch shape
            for name, value in list(out.items()):
                if keep is not None:
                    value = value.new_zeros(len(keep), *value.shape[1:]).index_put((keep,), value)
                out.set(name, value.reshape(*tensordict.batch_size, *value.shape[1:]))
        return out


def make_act_loss(actor: TensorDictModule, observation: FlatObservation, *, kl_weight: float = 10.0,
                  reduction: str = "mean") -> FlatInputLoss:
    """``ACTLoss`` (``L1 + kl_weight * KL``, Zhao et al. 2023) of :func:`~aed_rl.modules.make_act_actor`'s module on
    ``observation``'s vector; output ``loss_act`` and the metrics ``act_reconstruction_l1``, ``act_kl``
    (``reduction="none"``: all three per sample, ``[*B]``)."""
    loss = ACTLoss(actor, kl_weight=kl_weight, reduction=reduction)
    loss.set_keys(observation=observation.out_keys[0], action_chunk=keys.ACTION_CHUNK_KEY)
    return FlatInputLoss(loss, observation,
                         metrics={"loss_reconstruction": "act_reconstruction_l1", "loss_kl": "act_kl"})


def make_diffusion_loss(actor: DiffusionActor, observation: FlatObservation, *,
                        reduction: str = "mean") -> FlatInputLoss:
    """``DiffusionBCLoss`` (noise prediction, Chi et al. 2023) of :func:`~aed_rl.modules.make_diffusion_actor`'s
    module: the clean action is the flattened ``ACTION_CHUNK_KEY``; output ``loss_diffusion_bc``
    (``reduction="none"``: the squared errors ``[*B, H d_f]``)."""
    chunk = TensorDictModule(nn.Flatten(-2), in_keys=[keys.ACTION_CHUNK_KEY], out_keys=[actor.out_keys[0]])
    loss = DiffusionBCLoss(actor, reduction=reduction)
    loss.set_keys(observation=observation.out_keys[0], action=actor.out_keys[0])
    return FlatInputLoss(loss, TensorDictSequential(observation, chunk))
