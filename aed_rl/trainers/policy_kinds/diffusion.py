"""``policy="diffusion"``: TorchRL's diffusion policy, a DDPM over flat action chunks.

TorchRL's ``DiffusionActor`` (:func:`~aed_rl.modules.make_diffusion_actor`) whose denoiser is the
flow-matching baseline's :class:`~aed_rl.modules.ActionTransformer`, trained by TorchRL's
``DiffusionBCLoss`` (:func:`~aed_rl.objectives.make_diffusion_loss`), deployed as a ``ChunkPolicy`` over a
:class:`~aed_rl.modules.DiffusionPlanner` (the reverse DDPM chain). Takes AED's
``model.state_conditioning`` switch. Its own settings: :class:`DiffusionSettings`.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from torch import nn
from torchrl.objectives import LossModule

from aed_rl.modules import ActionTransformer, DiffusionPlanner, make_diffusion_actor
from aed_rl.objectives import make_diffusion_loss
from aed_rl.trainers.checks import positive
from aed_rl.trainers.policy_kinds.base import Switches, register_kind
from aed_rl.trainers.policy_kinds.baseline import BaselineKind, flat_observation, transformer_sizes

if TYPE_CHECKING:
    from aed_rl.trainers.configuration import TrainConfig

__all__ = ["Diffusion", "DiffusionSettings"]


@dataclass(frozen=True)
class DiffusionSettings:
    """The diffusion policy's settings (the ``[baseline]`` table's ``diffusion_*`` keys).

    Attributes:
        steps: DDPM steps ``T`` of ``DiffusionActor``: its training noise levels and its reverse chain
            (``baseline.diffusion_steps``).
    """

    steps: int

    def __post_init__(self) -> None:
        positive("BaselineConfig", diffusion_steps=self.steps)

    @classmethod
    def from_table(cls, baseline: Mapping[str, Any]) -> "DiffusionSettings":
        return cls(steps=baseline["diffusion_steps"])


@register_kind
class Diffusion(BaselineKind):
    """TorchRL's diffusion policy (see the module docstring)."""

    name = "diffusion"
    switches = ActionTransformer.SWITCHES

    def settings(self, baseline: Mapping[str, Any]) -> DiffusionSettings:
        return DiffusionSettings.from_table(baseline)

    def build_network(self, model_config: dict, dims: dict, switches: Switches,
                      baseline: Mapping[str, Any]) -> nn.Module:
        return make_diffusion_actor(observation=flat_observation(dims), num_steps=self.settings(baseline).steps,
                                    **transformer_sizes(model_config, dims), **switches)

    def make_loss(self, cfg: TrainConfig, network: nn.Module, dims: dict) -> LossModule:
        return make_diffusion_loss(network, flat_observation(dims))

    def planner(self, network: nn.Module, model_config: dict, dims: dict, **options: Any) -> DiffusionPlanner:
        return DiffusionPlanner(network, flat_observation(dims))
