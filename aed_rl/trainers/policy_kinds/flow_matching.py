"""``policy="flow_matching"``: AED's action flow matching alone, without the video expert and the dictionary.

:class:`~aed_rl.modules.FlowMatchingActionModel` (an :class:`~aed_rl.modules.ActionTransformer`: AED's
action-expert layers, cross-attending to the present), trained by ``FlowMatchingLoss(video=False)`` (the
action term of AED's flow-matching loss, with ``loss.action_weight``, ``loss.tau_shift`` and the time weighting),
deployed as a ``ChunkPolicy`` over a :class:`~aed_rl.modules.FlowMatchingSampler` (``model.euler_steps``
Euler steps, ``model.tau_shift``). Takes AED's ``model.state_conditioning`` switch.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from torch import nn
from torchrl.objectives import LossModule

from aed_rl.modules import ActionTransformer, FlowMatchingActionModel, FlowMatchingSampler
from aed_rl.objectives import make_aed_loss
from aed_rl.trainers.policy_kinds.base import Switches, register_kind
from aed_rl.trainers.policy_kinds.baseline import BaselineKind, transformer_sizes

if TYPE_CHECKING:
    from aed_rl.trainers.configuration import TrainConfig

__all__ = ["FlowMatching"]


@register_kind
class FlowMatching(BaselineKind):
    """The flow-matching chunk policy (see the module docstring)."""

    name = "flow_matching"
    switches = ActionTransformer.SWITCHES
    planner_options = ("steps", "shift")

    def build_network(self, model_config: dict, dims: dict, switches: Switches,
                      baseline: Mapping[str, Any]) -> nn.Module:
        return FlowMatchingActionModel(**transformer_sizes(model_config, dims), **switches)

    def make_loss(self, cfg: TrainConfig, network: nn.Module, dims: dict) -> LossModule:
        return make_aed_loss(network, cfg.loss.replace(video=False, interval_sampler="none"))

    def planner(self, network: nn.Module, model_config: dict, dims: dict, **options: Any) -> FlowMatchingSampler:
        options = {"steps": model_config["euler_steps"], "shift": model_config["tau_shift"], **options}
        return FlowMatchingSampler(network, cached=False, **options)
