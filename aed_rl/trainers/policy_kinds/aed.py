"""``policy="aed"``: the AED world action model, the one kind that reads the action history.

:class:`~aed_rl.modules.AEDWorldActionModel` (built by
:func:`~aed_rl.trainers.deployment.build_world_model` with every switch of its ``SWITCHES``), trained by
:func:`~aed_rl.objectives.make_aed_loss` (flow matching of video and actions + MT, after the
``ablation``), deployed as an :class:`~aed_rl.modules.AEDPolicy` that aggregates its live history as
training did (``deployment["aggregation"]``, App. H.2) and gets the FAST tokenizer when its model looks up
dictionary rows by ids.

Its windows gather the history and future latents, the history's dictionary input (token ids, or
aggregated actions for ``model.action_encoding="mlp"``) and, with the MT loss, the MT targets.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from torchrl.objectives import LossModule

from aed_rl.data import DemonstrationDataset, WindowFeature
from aed_rl.keys import FUTURE_LATENT_KEY, HISTORY_LATENT_KEY, TRANSITION_FEATURES_KEY
from aed_rl.modules import AEDPolicy, AEDWorldActionModel, AggregationMode, HistoryActionAggregator, action_tokenizer_from_state
from aed_rl.objectives import make_aed_loss
from aed_rl.trainers.deployment import build_world_model, model_dims
from aed_rl.trainers.policy_kinds.base import PolicyKind, Switches, rebuilding, register_kind

if TYPE_CHECKING:
    from aed_rl.trainers.configuration import TrainConfig
    from aed_rl.trainers.stages import PreparedStages

__all__ = ["AED"]


@register_kind
class AED(PolicyKind):
    """The AED world action model (see the module docstring)."""

    name = "aed"
    switches = AEDWorldActionModel.SWITCHES
    reads_history = True

    def check(self, cfg: TrainConfig) -> None:
        mc = cfg.model_config()
        if cfg.loss_config().transition and mc.horizon != mc.history:
            raise ValueError(f"TrainConfig: model.horizon={mc.horizon} must equal model.history={mc.history} while "
                             f"the MT loss runs (its frames are history / V = {mc.interval} steps apart, its action "
                             f"spans horizon / V = {mc.horizon / mc.intervals:g}); set both, or ablation='-MT'")

    def network_dims(self, cfg: TrainConfig, dataset: DemonstrationDataset, prepared: PreparedStages) -> dict:
        vocab_size = None if prepared.tokenizer is None else prepared.tokenizer.vocab_size
        return model_dims(dataset, prepared.latents, prepared.targets, prepared.instructions, vocab_size,
                          cfg.loss_config().transition)

    def build_network(self, model_config: dict, dims: dict, switches: Switches,
                      baseline: Mapping[str, Any]) -> AEDWorldActionModel:
        return build_world_model(model_config, dict(switches), dims)

    def make_loss(self, cfg: TrainConfig, network: AEDWorldActionModel, dims: dict) -> LossModule:
        return make_aed_loss(network, cfg.loss_config())

    def window_features(self, cfg: TrainConfig, prepared: PreparedStages) -> list[WindowFeature]:
        features = [WindowFeature(HISTORY_LATENT_KEY, prepared.latents, "history"),
                    WindowFeature(FUTURE_LATENT_KEY, prepared.latents, "future")]
        features += [WindowFeature(key, value, "step") for key, value in prepared.history_features().items()]
        if cfg.loss_config().transition:
            features.append(WindowFeature(TRANSITION_FEATURES_KEY, prepared.targets, "transition"))
        return features

    def deploy(self, network: AEDWorldActionModel, model_config: dict, deployment: dict, source: object,
               common: dict, overrides: dict) -> AEDPolicy:
        mc = model_config
        with rebuilding(source):
            aggregation = AggregationMode(deployment.get("aggregation", AggregationMode.AGG_TOK))
            tokenizer = None
            if network.reads_token_ids:
                tokenizer = action_tokenizer_from_state(deployment["tokenizer"], source=str(source))
        aggregator = HistoryActionAggregator(deployment["arm_mask"], mc["intervals"], mode=aggregation)
        own = dict(tokenizer=tokenizer, aggregator=aggregator, history=mc["history"], steps=mc["euler_steps"],
                   shift=mc["tau_shift"])
        return AEDPolicy(network, **{**common, **own, **overrides})
