"""What each ``TrainConfig.policy`` kind trains, with which loss, and what :func:`~aed_rl.trainers.load_policy` deploys.

- ``aed``: ``AEDWorldActionModel``, trained by ``make_aed_loss`` (flow matching
  of video and actions + MT), deployed as an ``AEDPolicy``;
- ``flow_matching``: :class:`~aed_rl.modules.FlowMatchingActionModel`, trained by
  ``FlowMatchingLoss(video=False)`` (AED's action term alone), deployed as a
  ``ChunkPolicy`` over a ``FlowMatchingSampler`` (Euler steps);
- ``act``: TorchRL's ``ACTModel`` (:func:`~aed_rl.modules.make_act_actor`), trained by
  TorchRL's ``ACTLoss`` (:func:`~aed_rl.objectives.make_act_loss`), deployed as a
  ``ChunkPolicy`` over an :class:`~aed_rl.modules.ACTPlanner`;
- ``diffusion``: TorchRL's ``DiffusionActor`` (:func:`~aed_rl.modules.make_diffusion_actor`),
  trained by TorchRL's ``DiffusionBCLoss`` (:func:`~aed_rl.objectives.make_diffusion_loss`),
  deployed as a ``ChunkPolicy`` over a :class:`~aed_rl.modules.DiffusionPlanner` (DDPM chain).

Same data, same budget: every kind trains in the same :func:`~aed_rl.trainers.train`
loop (optimiser, schedule, steps, batch size, seed) from the same replay buffer
and windows; the frozen stages (VAE, features) are the same cached ones.

What the baselines see: the present only — the current frame's frozen VAE
latents (``CURRENT_LATENT_KEY``: the cached latents AED's windows gather for
its history), the min-max normalised state and the instruction embedding.
ACT and diffusion get them as one flat vector
(:class:`~aed_rl.modules.FlatObservation`), which TorchRL's modules read. No
baseline sees past actions or frames, nor predicts video: that is what AED adds.

Sizes come from the same :class:`~aed_rl.config.ModelConfig`: width
``model_dim`` (``d_a``), ``layers``, ``heads``, ``head_dim``, ``mlp_ratio``,
horizon ``H`` and ``execute_steps``; the flow-matching baseline samples with
the same ``euler_steps`` and ``tau_shift``. The flow-matching and diffusion
baselines share one network (:class:`~aed_rl.modules.ActionTransformer`: AED's
action-expert layers, cross-attending to the inputs), which also takes AED's
``model.state_conditioning`` switch (``ACTION_TRANSFORMER_SWITCHES``); ACT
has ``layers`` encoder and ``layers`` decoder layers. Trainable parameters at
the ``cpu`` preset (Meta-World: ``d_f=4``, ``d_s=39``; ``R=32`` latent tokens
of ``c_z=16``; hashing instructions ``T_c=16, d_c=64``), printed by ``aed-rl train``:

=================  ==========  ===================================================
kind               parameters
=================  ==========  ===================================================
``aed``            5.17 M      4.36 M without the MT predictor (training only)
``flow_matching``  1.25 M      the action expert's 4 layers alone are 1.06 M
``act``            2.07 M      0.79 M encoder, 1.06 M decoder, 0.20 M ``obs_proj``
``diffusion``      1.25 M      the flow-matching network
=================  ==========  ===================================================

The baselines are smaller by what they lack (the video expert, the
dictionary, the visual memory). For a parameter-matched comparison widen
them: ``model.model_dim=256 model.head_dim=64`` gives 4.85 M (flow
matching, diffusion) and 7.81 M (ACT).
"""
from __future__ import annotations

from torch import nn
from torchrl.objectives import LossModule

from aed_rl.data import DemonstrationDataset
from aed_rl.modules import (
    ACTPlanner,
    ChunkPlanner,
    DiffusionPlanner,
    FlatObservation,
    FlowMatchingActionModel,
    FlowMatchingSampler,
    make_act_actor,
    make_diffusion_actor,
)
from aed_rl.objectives import make_act_loss, make_aed_loss, make_diffusion_loss
from aed_rl.trainers.configuration import ACTION_TRANSFORMER_SWITCHES, POLICY_KINDS, BaselineConfig, TrainConfig
from aed_rl.trainers.deployment import build_world_model, model_dims

__all__ = ["network_dims", "build_network", "make_policy_loss", "make_planner"]

_BASELINE_DIMS = ("action_dim", "state_dim", "latent_tokens", "latent_channels", "text_dim")


def _check(kind: str) -> None:
    if kind not in POLICY_KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; expected one of {POLICY_KINDS}")


def network_dims(cfg: TrainConfig, dataset: DemonstrationDataset, prepared) -> dict:
    """The data-dependent sizes of ``cfg.policy``'s network (saved in the checkpoint)."""
    vocab_size = None if prepared.tokenizer is None else prepared.tokenizer.vocab_size
    dims = model_dims(dataset, prepared.latents, prepared.targets, prepared.instructions, vocab_size,
                      cfg.policy == "aed" and cfg.loss_config().transition)
    if cfg.policy == "aed":
        return dims
    return {**{k: dims[k] for k in _BASELINE_DIMS}, "text_tokens": int(prepared.instructions.shape[1])}


def _sizes(model_config: dict, dims: dict) -> dict:
    """:class:`~aed_rl.modules.ActionTransformer` arguments."""
    mc = model_config
    return dict(action_dim=dims["action_dim"], state_dim=dims["state_dim"], latent_channels=dims["latent_channels"],
                latent_tokens=dims["latent_tokens"], text_dim=dims["text_dim"], model_dim=mc["model_dim"],
                layers=mc["layers"], heads=mc["heads"], head_dim=mc["head_dim"], horizon=mc["horizon"],
                mlp_ratio=mc["mlp_ratio"])


def _flat_observation(dims: dict) -> FlatObservation:
    return FlatObservation(latent_tokens=dims["latent_tokens"], latent_channels=dims["latent_channels"],
                           state_dim=dims["state_dim"], text_tokens=dims["text_tokens"], text_dim=dims["text_dim"])


def build_network(kind: str, model_config: dict, dims: dict, *, switches: dict, baseline: dict) -> nn.Module:
    """The network of ``kind`` from the saved sizes (a :class:`~aed_rl.config.ModelConfig` dict), AED's switches,
    :func:`network_dims` and a :class:`~aed_rl.trainers.BaselineConfig` dict."""
    _check(kind)
    if kind == "aed":
        return build_world_model(model_config, switches, dims)
    # the baselines on ActionTransformer take its switches; checkpoints from before them have none
    taken = ACTION_TRANSFORMER_SWITCHES.get(kind, ())
    sizes = {**_sizes(model_config, dims), **{k: v for k, v in switches.items() if k in taken}}
    b = BaselineConfig(**baseline)
    if kind == "flow_matching":
        return FlowMatchingActionModel(**sizes)
    if kind == "act":
        return make_act_actor(observation_dim=_flat_observation(dims).dim, action_dim=sizes["action_dim"],
                              horizon=sizes["horizon"], model_dim=sizes["model_dim"], heads=sizes["heads"],
                              layers=sizes["layers"], mlp_ratio=sizes["mlp_ratio"], latent_dim=b.act_latent_dim,
                              dropout=b.act_dropout)
    return make_diffusion_actor(observation=_flat_observation(dims), num_steps=b.diffusion_steps, **sizes)


def make_policy_loss(cfg: TrainConfig, network: nn.Module, dims: dict) -> LossModule:
    """The loss that trains ``cfg.policy``'s ``network`` (see the module docstring)."""
    if cfg.policy == "aed":
        return make_aed_loss(network, cfg.loss_config())
    if cfg.policy == "flow_matching":  # AED's action flow-matching term alone
        return make_aed_loss(network, cfg.loss.replace(video=False, interval_sampler="none"))
    if cfg.policy == "act":
        return make_act_loss(network, _flat_observation(dims), kl_weight=cfg.baseline.act_kl_weight)
    return make_diffusion_loss(network, _flat_observation(dims))


def make_planner(kind: str, network: nn.Module, model_config: dict, dims: dict, **options) -> ChunkPlanner:
    """A baseline's trained ``network`` as the :class:`~aed_rl.modules.ChunkPlanner` of its
    :class:`~aed_rl.modules.ChunkPolicy`; ``options`` (flow matching only): ``steps``, ``shift``."""
    _check(kind)
    if kind == "aed":
        raise ValueError("make_planner: policy='aed' deploys as an AEDPolicy (see load_policy)")
    if kind == "flow_matching":
        options = {"steps": model_config["euler_steps"], "shift": model_config["tau_shift"], **options}
        return FlowMatchingSampler(network, cached=False, **options)
    if options:
        raise ValueError(f"make_planner: policy={kind!r} takes no {sorted(options)} (Euler steps and shift are "
                         "flow matching's)")
    planner = ACTPlanner if kind == "act" else DiffusionPlanner
    return planner(network, _flat_observation(dims))
