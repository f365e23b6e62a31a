"""What a checkpoint must hold to rebuild a deployable policy, and the model built from it.

:func:`deployment_state` gathers, as weights-only-loadable values, everything
:func:`~aed_rl.trainers.load_policy` needs besides the world model's weights:
the model's sizes and switches, the data-dependent dimensions, the frozen
VAE, the FAST tokenizer (``None`` for the MLP encoding, which needs none),
the action and state normalisation, the arm mask, the image size and
cameras, and each training task's instruction embedding; which policy kind
was trained (``policy``, absent in checkpoints from before the baselines:
``"aed"``) with its ``baseline`` settings; and how the policy turns its
history into dictionary input (``aggregation``, an
:class:`~aed_rl.modules.AggregationMode` value; absent in checkpoints from
before the App. H.2 ablations: ``"agg_tok"``).
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch

from aed_rl.config import ModelConfig
from aed_rl.data import DemonstrationDataset, MinMaxNormalizer
from aed_rl.modules import AEDWorldActionModel

if TYPE_CHECKING:  # the policy kinds build from this module, and the configuration validates against them
    from aed_rl.trainers.configuration import TrainConfig

__all__ = ["deployment_state", "build_world_model", "DEPLOYMENT_KEYS"]

#: Entries of ``checkpoint["deployment"]``.
DEPLOYMENT_KEYS = ("model_config", "switches", "dims", "vae_config", "vae", "tokenizer", "arm_mask",
                   "action_min", "action_scale", "state_min", "state_scale", "image_size", "cameras",
                   "tasks", "instructions", "instruction_embeddings", "instruction_encoder", "text_dim")


def model_dims(dataset: DemonstrationDataset, latents: torch.Tensor, targets: torch.Tensor,
               instructions: torch.Tensor, vocab_size: int | None, transition: bool) -> dict:
    """The data-dependent sizes of the world model (``AEDWorldActionModel.from_config`` arguments;
    ``vocab_size=None``: no tokenizer, the preset's ``dictionary_size``)."""
    return {"action_dim": dataset.manifest.action_dim, "state_dim": dataset.manifest.state_dim,
            "latent_tokens": int(latents.shape[1]), "latent_channels": int(latents.shape[2]),
            "text_dim": int(instructions.shape[-1]), "vocab_size": None if vocab_size is None else int(vocab_size),
            "transition_dim": int(targets.shape[-1]) if transition else None,
            "transition_tokens": int(targets.shape[1]) if transition else None}


def build_world_model(model_config: dict, switches: dict, dims: dict) -> AEDWorldActionModel:
    """``AEDWorldActionModel`` from the saved sizes (a :class:`ModelConfig` dict), switches and dims."""
    return AEDWorldActionModel.from_config(ModelConfig.from_dict(model_config), **dims, **switches)


def deployment_state(cfg: TrainConfig, dataset: DemonstrationDataset, prepared, dims: dict,
                     state_normalizer: MinMaxNormalizer) -> dict:
    """The ``checkpoint["deployment"]`` dict (:data:`DEPLOYMENT_KEYS`, ``policy``, ``baseline`` and
    ``aggregation``)."""
    action = dataset.normalizer
    manifest = dataset.manifest
    return {
        "policy": cfg.policy,
        "baseline": dataclasses.asdict(cfg.baseline),
        "model_config": dataclasses.asdict(cfg.model_config()),
        "switches": cfg.model_switches(),
        "dims": dims,
        "vae_config": dataclasses.asdict(cfg.vae),
        "vae": prepared.vae.state_dict(),
        "aggregation": cfg.aggregation_mode().value,
        "tokenizer": None if prepared.tokenizer is None else prepared.tokenizer.state_dict(),
        "arm_mask": cfg.tokenizer.summed_dimensions(manifest.arm_mask),  # the dimensions Eq. 2 sums
        "action_min": action.minimum.clone(),
        "action_scale": action.scale.clone(),
        "state_min": state_normalizer.minimum.clone(),
        "state_scale": state_normalizer.scale.clone(),
        "image_size": manifest.image_size,
        "cameras": list(manifest.cameras),
        "tasks": list(manifest.tasks),
        "instructions": list(manifest.instructions),
        "instruction_embeddings": prepared.instructions.clone(),
        "instruction_encoder": cfg.features.instruction_encoder,
        "text_dim": cfg.features.text_dim,
    }
