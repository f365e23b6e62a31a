"""What the peer baselines share: they see the present only, and deploy as a ``ChunkPolicy`` over a planner.

A baseline's windows hold the current frame's frozen VAE latents
(``CURRENT_LATENT_KEY``: the cached latents AED's windows gather for its
history), the min-max normalised state and the instruction embedding. ACT
and diffusion get them as one flat vector (:func:`flat_observation`), which
TorchRL's modules read. No baseline sees past actions or frames, nor predicts
video: that is what AED adds. Sizes come from the same
:class:`~aed_rl.config.ModelConfig` as AED's (:func:`transformer_sizes`).
"""
from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

from torch import nn

from aed_rl.data import DemonstrationDataset, WindowFeature
from aed_rl.keys import CURRENT_LATENT_KEY
from aed_rl.modules import ChunkPlanner, ChunkPolicy, FlatObservation
from aed_rl.trainers.deployment import model_dims
from aed_rl.trainers.policy_kinds.base import PolicyKind

if TYPE_CHECKING:
    from aed_rl.trainers.configuration import TrainConfig
    from aed_rl.trainers.stages import PreparedStages

__all__ = ["BaselineKind", "PLANNER_OPTIONS", "flat_observation", "transformer_sizes"]

#: ``load_policy`` keyword arguments that go to a baseline's planner, not to its ``ChunkPolicy``.
PLANNER_OPTIONS = ("steps", "shift")
#: The data-dependent sizes a baseline's network takes (of :func:`~aed_rl.trainers.deployment.model_dims`).
_DIMS = ("action_dim", "state_dim", "latent_tokens", "latent_channels", "text_dim")


def transformer_sizes(model_config: dict, dims: dict) -> dict:
    """:class:`~aed_rl.modules.ActionTransformer` size arguments from a saved
    :class:`~aed_rl.config.ModelConfig` dict and a baseline's dims."""
    mc = model_config
    return dict(action_dim=dims["action_dim"], state_dim=dims["state_dim"], latent_channels=dims["latent_channels"],
                latent_tokens=dims["latent_tokens"], text_dim=dims["text_dim"], model_dim=mc["model_dim"],
                layers=mc["layers"], heads=mc["heads"], head_dim=mc["head_dim"], horizon=mc["horizon"],
                mlp_ratio=mc["mlp_ratio"])


def flat_observation(dims: dict) -> FlatObservation:
    """The one flat observation vector that TorchRL's ACT and diffusion modules read."""
    return FlatObservation(latent_tokens=dims["latent_tokens"], latent_channels=dims["latent_channels"],
                           state_dim=dims["state_dim"], text_tokens=dims["text_tokens"], text_dim=dims["text_dim"])


class BaselineKind(PolicyKind):
    """A peer baseline: trained on the present (current latents, state, instruction), deployed as a
    :class:`~aed_rl.modules.ChunkPolicy` over :meth:`planner`.

    Attributes:
        planner_options: the :data:`PLANNER_OPTIONS` its planner takes.
    """

    planner_options: ClassVar[tuple[str, ...]] = ()

    def network_dims(self, cfg: TrainConfig, dataset: DemonstrationDataset, prepared: PreparedStages) -> dict:
        vocab_size = None if prepared.tokenizer is None else prepared.tokenizer.vocab_size
        dims = model_dims(dataset, prepared.latents, prepared.targets, prepared.instructions, vocab_size, False)
        return {**{k: dims[k] for k in _DIMS}, "text_tokens": int(prepared.instructions.shape[1])}

    def window_features(self, cfg: TrainConfig, prepared: PreparedStages) -> list[WindowFeature]:
        return [WindowFeature(CURRENT_LATENT_KEY, prepared.latents, "step")]

    @abstractmethod
    def planner(self, network: nn.Module, model_config: dict, dims: dict, **options: Any) -> ChunkPlanner:
        """The trained ``network`` as a planner; ``options``: :attr:`planner_options` (checked by
        :meth:`check_planner_options`)."""

    def check_planner_options(self, options: Mapping[str, Any]) -> None:
        """Refuse :data:`PLANNER_OPTIONS` its planner does not take."""
        refused = sorted(set(options) - set(self.planner_options))
        if refused:
            raise ValueError(f"make_planner: policy={self.name!r} takes no {refused} (Euler steps and shift are "
                             "flow matching's)")

    def deploy(self, network: nn.Module, model_config: dict, deployment: dict, source: object, common: dict,
               overrides: dict) -> ChunkPolicy:
        overrides = dict(overrides)
        options = {name: overrides.pop(name) for name in PLANNER_OPTIONS if name in overrides}
        self.check_planner_options(options)
        planner = self.planner(network, model_config, deployment["dims"], **options)
        return ChunkPolicy(planner, **{**common, **overrides})
