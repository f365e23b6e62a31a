"""``policy="act"``: TorchRL's Action Chunking Transformer, a CVAE over action chunks.

TorchRL's ``ACTModel`` (:func:`~aed_rl.modules.make_act_actor`: ``model.layers`` encoder and
``model.layers`` decoder layers of width ``model.model_dim``) over the flat observation, trained by
TorchRL's ``ACTLoss`` (:func:`~aed_rl.objectives.make_act_loss`: L1 reconstruction + ``beta`` KL),
deployed as a ``ChunkPolicy`` over an :class:`~aed_rl.modules.ACTPlanner`. Takes no switches (its state
is part of its flat input). Its own settings: :class:`ACTSettings`.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from torch import nn
from torchrl.objectives import LossModule

from aed_rl.modules import ACTPlanner, make_act_actor
from aed_rl.objectives import make_act_loss
from aed_rl.trainers.checks import fraction, non_negative, positive
from aed_rl.trainers.policy_kinds.base import Switches, register_kind
from aed_rl.trainers.policy_kinds.baseline import BaselineKind, flat_observation

if TYPE_CHECKING:
    from aed_rl.trainers.configuration import TrainConfig

__all__ = ["ACT", "ACTSettings"]


@dataclass(frozen=True)
class ACTSettings:
    """ACT's settings (the ``[baseline]`` table's ``act_*`` keys).

    Attributes:
        kl_weight: ``beta`` of ``ACTLoss`` (``baseline.act_kl_weight``).
        latent_dim: the CVAE latent width (``baseline.act_latent_dim``).
        dropout: dropout in the transformer layers (``baseline.act_dropout``).

    Examples:
        >>> ACTSettings.from_table({"act_kl_weight": 10.0, "act_latent_dim": 0, "act_dropout": 0.1})
        Traceback (most recent call last):
            ...
        ValueError: BaselineConfig: act_latent_dim must be a finite number > 0, got 0
    """

    kl_weight: float
    latent_dim: int
    dropout: float

    def __post_init__(self) -> None:
        positive("BaselineConfig", act_latent_dim=self.latent_dim)
        non_negative("BaselineConfig", act_kl_weight=self.kl_weight)
        fraction("BaselineConfig", act_dropout=self.dropout)

    @classmethod
    def from_table(cls, baseline: Mapping[str, Any]) -> "ACTSettings":
        return cls(kl_weight=baseline["act_kl_weight"], latent_dim=baseline["act_latent_dim"],
                   dropout=baseline["act_dropout"])


@register_kind
class ACT(BaselineKind):
    """TorchRL's ACT (see the module docstring)."""

    name = "act"

    def settings(self, baseline: Mapping[str, Any]) -> ACTSettings:
        return ACTSettings.from_table(baseline)

    def build_network(self, model_config: dict, dims: dict, switches: Switches,
                      baseline: Mapping[str, Any]) -> nn.Module:
        mc, own = model_config, self.settings(baseline)
        return make_act_actor(observation_dim=flat_observation(dims).dim, action_dim=dims["action_dim"],
                              horizon=mc["horizon"], model_dim=mc["model_dim"], heads=mc["heads"],
                              layers=mc["layers"], mlp_ratio=mc["mlp_ratio"], latent_dim=own.latent_dim,
                              dropout=own.dropout)

    def make_loss(self, cfg: TrainConfig, network: nn.Module, dims: dict) -> LossModule:
        return make_act_loss(network, flat_observation(dims), kl_weight=cfg.policy_settings().kl_weight)

    def planner(self, network: nn.Module, model_config: dict, dims: dict, **options: Any) -> ACTPlanner:
        return ACTPlanner(network, flat_observation(dims))
