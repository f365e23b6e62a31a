"""``SamplerPlanner``: the base of the planners that choose among a flow policy's chunks (the best of ``N``
by a critic, the chunk of a noise actor's noise)."""
from __future__ import annotations

from torch import nn

from aed_rl.modules.sampler import FlowMatchingSampler

__all__ = ["SamplerPlanner"]


class SamplerPlanner(nn.Module):
    """A chunk planner (:class:`~aed_rl.modules.ChunkPlanner`) over the flow policy's ``sampler``: its model,
    horizon and action size are the sampler's; subclasses define ``sample(td) -> [B, H, d_f]``."""

    def __init__(self, sampler: FlowMatchingSampler) -> None:
        super().__init__()
        self.sampler = sampler

    @property
    def model(self) -> nn.Module:
        """The sampler's model (what :class:`~aed_rl.modules.AEDPolicy` builds its inputs for)."""
        return self.sampler.model

    @property
    def horizon(self) -> int:
        return self.sampler.horizon

    @property
    def action_dim(self) -> int:
        return self.sampler.action_dim
