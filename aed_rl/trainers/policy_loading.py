"""``load_policy``: a trained checkpoint -> a ready :class:`~aed_rl.modules.AEDPolicy` (or a baseline's
:class:`~aed_rl.modules.ChunkPolicy`)."""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch

from aed_rl.config import ModelConfig
from aed_rl.data import MinMaxNormalizer
from aed_rl.devices import resolve_device
from aed_rl.modules import ChunkPolicy, InstructionEncoder
from aed_rl.trainers.checkpoint import CheckpointError, load_checkpoint
from aed_rl.trainers.configuration import BaselineConfig, FeatureConfig, VAEConfig
from aed_rl.trainers.deployment import DEPLOYMENT_KEYS
from aed_rl.trainers.policy_kinds import KINDS, build_network, rebuilding
from aed_rl.trainers.stages import make_instruction_encoder, make_vae

__all__ = ["load_policy", "deployed_weights", "StoredInstructionEncoder"]


class StoredInstructionEncoder(InstructionEncoder):
    """The training tasks' stored instruction embeddings; other texts go to ``fallback`` (if any).

    Args:
        instructions: the stored texts. embeddings: ``[n, T_c, d_c]``.

    Keyword Args:
        fallback: an encoder for unseen instructions (``None``: they are refused).

    Examples:
        >>> import torch
        >>> enc = StoredInstructionEncoder(["reach"], torch.ones(1, 2, 3))
        >>> enc(["reach", "reach"]).shape
        torch.Size([2, 2, 3])
    """

    def __init__(self, instructions: list[str], embeddings: torch.Tensor, *,
                 fallback: InstructionEncoder | None = None) -> None:
        super().__init__()
        if embeddings.ndim != 3 or embeddings.shape[0] != len(instructions):
            raise ValueError(f"StoredInstructionEncoder: embeddings must be [{len(instructions)}, T_c, d_c], "
                             f"got {list(embeddings.shape)}")
        self.num_tokens, self.embed_dim = int(embeddings.shape[1]), int(embeddings.shape[2])
        self._cache.update({text: emb.float() for text, emb in zip(instructions, embeddings)})
        self.fallback = fallback

    def encode_uncached(self, texts: list[str]) -> torch.Tensor:
        if self.fallback is None:
            raise ValueError(f"instruction(s) {texts} were not among the training tasks' "
                             f"{sorted(self._cache)} and no fallback encoder is available")
        return self.fallback(texts)


def deployed_weights(state: dict) -> dict:
    """The network's weights to deploy: the EMA's when the run kept one (``optim.ema_decay``), else the last."""
    if "ema" not in state:
        return state["model"]
    return {name[len("module."):]: value for name, value in state["ema"].items() if name.startswith("module.")}


def load_policy(checkpoint_path: str | os.PathLike, *, device: str | torch.device = "cpu", state: dict | None = None,
                **policy_kwargs) -> ChunkPolicy:
    """Rebuild the trained policy: its network, the frozen VAE, normalisation, instructions (and AED's
    history aggregation and tokenizer).

    The checkpoint's ``deployment["policy"]`` says which kind was trained (a registered
    :mod:`~aed_rl.trainers.policy_kinds` entry, which deploys it; ``"aed"`` when absent);
    ``policy.kind`` tells it back. An AED policy aggregates its live history as
    training did (``deployment["aggregation"]``, App. H.2: Agg->Tok, Tok->Agg or
    MLP) and gets the FAST tokenizer only when its model looks up dictionary
    rows by ids (not for the MLP encoding, nor without an action prefix).

    Args:
        checkpoint_path: a checkpoint written by :func:`~aed_rl.trainers.train`.

    Keyword Args:
        device: where the policy runs (:func:`~aed_rl.devices.resolve_device`; the checkpoint may come from any
            device). Its inputs may live on the CPU (an env's): it moves them, and writes its outputs on the
            input tensordict's device.
        state: the checkpoint as the caller already loaded it (:func:`~aed_rl.trainers.load_checkpoint` of
            ``checkpoint_path``), so that a large one is read once; default: loaded here.
        **policy_kwargs: override :class:`~aed_rl.modules.AEDPolicy` arguments (``execute_steps``,
            ``steps``, ``cached``, keys...) or, for a baseline, :class:`~aed_rl.modules.ChunkPolicy`
            ones (and ``steps``/``shift`` for flow matching); defaults come from the training config.

    Returns:
        an :class:`~aed_rl.modules.AEDPolicy` (``policy="aed"``) or a :class:`~aed_rl.modules.ChunkPolicy`
        over the baseline's planner.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: corrupted, foreign, of an unknown policy kind, or without the deployment entries.

    Examples:
        >>> load_policy("/nonexistent/checkpoint.pt")
        Traceback (most recent call last):
            ...
        FileNotFoundError: checkpoint /nonexistent/checkpoint.pt not found
    """
    path = Path(checkpoint_path)
    state = load_checkpoint(path) if state is None else state
    deploy = state.get("deployment")
    missing = [k for k in DEPLOYMENT_KEYS if not isinstance(deploy, dict) or k not in deploy]
    if missing:
        raise CheckpointError(f"{path} is a checkpoint without deployment entries {missing}: "
                              "not written by aed_rl.trainers.train")
    kind = deploy.get("policy", "aed")  # checkpoints from before the baselines hold AED's
    if kind not in KINDS:
        raise CheckpointError(f"{path}: policy kind {kind!r} is not one of {tuple(KINDS)}")
    with rebuilding(path):
        mc = dataclasses.asdict(ModelConfig.from_dict(deploy["model_config"]))  # old field names converted
        baseline = dataclasses.asdict(BaselineConfig(**deploy.get("baseline", {})))  # absent before the baselines
        network = build_network(kind, mc, deploy["dims"], switches=deploy["switches"], baseline=baseline)
        network.load_state_dict(deployed_weights(state))
        vae = make_vae(deploy["image_size"], VAEConfig(**deploy["vae_config"]))
        vae.load_state_dict(deploy["vae"])
    fallback = None
    if deploy["instruction_encoder"] == "hashing":  # deterministic: re-encodes unseen texts exactly as training did
        fallback = make_instruction_encoder(FeatureConfig(text_dim=deploy["text_dim"]))
    low = deploy["action_min"]
    states = MinMaxNormalizer(deploy["state_min"], deploy["state_min"] + deploy["state_scale"], scale_floor=1e-12)
    common = dict(
        vae=vae,
        instruction_encoder=StoredInstructionEncoder(deploy["instructions"], deploy["instruction_embeddings"],
                                                     fallback=fallback),
        action_low=low, action_high=low + deploy["action_scale"], normalize_state=states.normalize,
        execute_steps=mc["execute_steps"],
    )
    policy = KINDS[kind].deploy(network, mc, deploy, path, common, policy_kwargs)
    policy.kind = kind
    policy.image_size, policy.cameras, policy.tasks = deploy["image_size"], deploy["cameras"], deploy["tasks"]
    policy.state_dim = deploy["dims"]["state_dim"]  # evaluate checks it against the env's
    return policy.to(resolve_device(device))
