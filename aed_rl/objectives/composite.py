"""The full objective ``L = L_FM + lambda_m L_MT`` (paper Sec. 3.3, Eq. 10) as one loss."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from aed_rl.objectives.common import AEDLossModule
from aed_rl.objectives.flow_matching import FlowMatchingLoss
from aed_rl.objectives.transition import MotionAwareTransitionLoss

__all__ = ["AEDLoss", "total_loss"]


def total_loss(loss_td: TensorDictBase) -> torch.Tensor:
    """Sum of the trainable ``loss_*`` entries of a loss output (metrics are skipped).

    Raises:
        ValueError: no ``loss_*`` entry, or one that is not a scalar (a loss
            built with ``reduction="none"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> total_loss(TensorDict({"loss_a": torch.tensor(1.0), "loss_b": torch.tensor(2.0),
        ...                        "a_mse": torch.tensor(5.0)}, []))
        tensor(3.)
    """
    terms = {key: value for key, value in loss_td.items() if isinstance(key, str) and key.startswith("loss_")}
    if not terms:
        raise ValueError(f"total_loss: no 'loss_*' entry among {sorted(map(str, loss_td.keys()))}")
    for key, term in terms.items():
        if term.numel() != 1:
            raise ValueError(f"total_loss: {key!r} has shape {list(term.shape)}, expected a scalar "
                             "(a loss with reduction 'mean' or 'sum')")
    return torch.stack([term.reshape(()) for term in terms.values()]).sum()


class AEDLoss(AEDLossModule):
    """Flow matching then (optionally) MT on the same tensordict: one model forward.

    :class:`FlowMatchingLoss` writes the world model's outputs, among them
    the action hidden states, into the input tensordict;
    :class:`MotionAwareTransitionLoss` then reads them there. The output holds
    both losses' entries; :func:`total_loss` of it is
    ``lambda_a L_a + lambda_v L_v + lambda_m L_MT``. With ``transition=None``
    this is the -MT ablation (flow matching only).

    Args:
        flow_matching (FlowMatchingLoss): owns the world model.
        transition (MotionAwareTransitionLoss, optional): its predictor
            should be the world model's (``model.transition_predictor``), so
            that the hidden states it reads carry gradients into the model.

    ``set_keys(name=key)`` and ``loss_mask_key`` forward to every sub-loss
    (that accepts ``name``); ``reduction`` is the sub-losses' (they must
    agree); ``reset_parameters_recursive`` resets both.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from aed_rl import keys
        >>> from aed_rl.objectives import FlowMatchingLoss, MotionAwareTransitionLoss
        >>> class Model(torch.nn.Module):  # stand-in: velocities and hidden states
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.embed, self.head = torch.nn.Linear(3, 4), torch.nn.Linear(4, 3)
        ...         self.video = torch.nn.Linear(5, 5)
        ...         self.transition_predictor = Predictor()
        ...     def forward(self, noisy_action, noisy_latent):
        ...         hidden = self.embed(noisy_action)
        ...         return self.head(hidden), self.video(noisy_latent), hidden
        >>> class Predictor(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.proj = torch.nn.Linear(4, 6)
        ...     def forward(self, h, u, u_valid):
        ...         w = u_valid.unsqueeze(-1).float()
        ...         return h + self.proj((u * w).sum(1) / w.sum(1)).unsqueeze(1)
        >>> net = Model()
        >>> model = TensorDictModule(net, in_keys=[keys.NOISY_ACTION_KEY, keys.NOISY_LATENT_KEY],
        ...     out_keys=[keys.ACTION_VELOCITY_KEY, keys.VIDEO_VELOCITY_KEY, keys.ACTION_HIDDEN_KEY])
        >>> loss = AEDLoss(FlowMatchingLoss(model), MotionAwareTransitionLoss(net.transition_predictor))
        >>> data = TensorDict({
        ...     keys.ACTION_CHUNK_KEY: torch.randn(2, 8, 3),
        ...     keys.FUTURE_LATENT_KEY: torch.randn(2, 4, 6, 5),
        ...     keys.TRANSITION_FEATURES_KEY: torch.randn(2, 5, 2, 6),
        ... }, batch_size=[2])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action_fm', 'loss_transition', 'loss_video_fm']
        >>> total_loss(out).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """No keys of its own: ``set_keys`` forwards to the sub-losses."""

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self, flow_matching: FlowMatchingLoss, transition: MotionAwareTransitionLoss | None = None
    ) -> None:
        if not isinstance(flow_matching, FlowMatchingLoss):
            raise TypeError(f"AEDLoss: flow_matching must be a FlowMatchingLoss, got {type(flow_matching).__name__}")
        if transition is not None and not isinstance(transition, MotionAwareTransitionLoss):
            raise TypeError(
                f"AEDLoss: transition must be a MotionAwareTransitionLoss or None, got {type(transition).__name__}"
            )
        if transition is not None and transition.reduction != flow_matching.reduction:
            raise ValueError(f"AEDLoss: the sub-losses' reductions differ: flow matching "
                             f"{flow_matching.reduction!r}, transition {transition.reduction!r}")
        super().__init__(reduction=flow_matching.reduction)
        self.flow_matching = flow_matching
        self.transition = transition

    def _losses(self) -> list[LossModule]:
        return [self.flow_matching] + ([self.transition] if self.transition is not None else [])

    @property
    def loss_mask_key(self) -> NestedKey | str | None:
        """The sub-losses' :attr:`~torchrl.objectives.LossModule.loss_mask_key` (set on both)."""
        return self.flow_matching.loss_mask_key

    @loss_mask_key.setter
    def loss_mask_key(self, value: NestedKey | str | None) -> None:
        for loss in self._losses():
            loss.loss_mask_key = value

    def set_keys(self, **kwargs) -> None:
        """Forward each ``name=key`` to the sub-losses that accept ``name``."""
        for name, value in kwargs.items():
            targets = [loss for loss in self._losses() if name in loss._AcceptedKeys.__dataclass_fields__]
            if not targets:
                raise ValueError(f"AEDLoss: no sub-loss accepts the key {name!r}")
            for loss in targets:
                loss.set_keys(**{name: value})

    @property
    def in_keys(self) -> list[NestedKey]:
        produced = set(self.flow_matching.world_model.out_keys)
        keys = [key for loss in self._losses() for key in loss.in_keys if key not in produced]
        return list(dict.fromkeys(keys))

    def _default_out_keys(self) -> list[str]:
        return [key for loss in self._losses() for key in loss.out_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Run flow matching, then MT on the tensordict it filled; merge their outputs."""
        out = self.flow_matching(tensordict)
        if self.transition is not None:
            out.update(self.transition(tensordict))
        return out
