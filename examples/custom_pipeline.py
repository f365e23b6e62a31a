"""Compose aed_rl's TensorDictModules and losses into your own TorchRL training pipeline.

Every piece is a TensorDict-in, TensorDict-out module with explicit keys, so
they snap together with TorchRL's own tools:

- data: a ``TensorDictReplayBuffer`` over the dataset's storage, with
  :class:`~aed_rl.data.WindowTransform` turning sampled rows into windows;
- frozen encoders (video VAE, MT target encoder, instruction embeddings) as
  ``TensorDictModule``s in a ``TensorDictSequential``;
- the world model as ``TensorDictSequential(aggregator -> tokenizer -> model)``:
  the losses call it like any TorchRL module, so the history is aggregated
  (paper Eq. 2) and tokenized (FAST) inside the forward the losses run;
- the losses (:func:`~aed_rl.objectives.make_aed_loss`): flow matching + MT.

Run on a small synthetic dataset (no simulator needed):

    python examples/custom_pipeline.py --out /tmp/pipeline --steps 20
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from aed_rl import keys as K
from aed_rl.config import get_preset
from aed_rl.data import WindowSampler, WindowTransform, write_synthetic_dataset
from aed_rl.modules import (
    ActionTokenizerModule,
    AEDWorldActionModel,
    ConvTargetEncoder,
    ConvVideoVAE,
    FASTActionTokenizer,
    HashingInstructionEncoder,
    HistoryActionAggregator,
)
from aed_rl.objectives import LossConfig, make_aed_loss, total_loss


class TransitionTargets(nn.Module):
    """``F`` on frames ``t, t+k, ..., t+Vk``.

    ``image [B, 3, S, W]``, ``future [B, V, 3, S, W]`` -> ``[B, V+1, B_z, d_z]``.
    """

    def __init__(self, encoder: ConvTargetEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, image: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
        return self.encoder(torch.cat([image[:, None], future], dim=1))


class InstructionEmbedding(nn.Module):
    """Instruction strings (a ``NonTensorStack``) -> ``[B, T_c, d_c]``, cached per unique text."""

    def __init__(self, encoder: HashingInstructionEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, texts) -> torch.Tensor:
        return self.encoder(texts.tolist() if hasattr(texts, "tolist") else list(texts))


def main(out: str, *, steps: int = 20, batch_size: int = 8, seed: int = 0) -> dict[str, float]:
    torch.manual_seed(seed)
    cfg = get_preset("tiny")

    # -- data: rows from the dataset's storage -> windows, through a TorchRL replay buffer ---------
    dataset = write_synthetic_dataset(Path(out) / "data", lengths=(40, 25, 60, 30), image_size=cfg.image_size)
    windows = WindowSampler(dataset, history=cfg.history, intervals=cfg.intervals, horizon=cfg.horizon)
    buffer = TensorDictReplayBuffer(storage=dataset.storage(), sampler=RandomSampler(), batch_size=batch_size,
                                    transform=WindowTransform(windows))

    # -- frozen encoders, as one TensorDictSequential -------------------------------------------
    vae = ConvVideoVAE(cfg.image_size, latent_channels=8, width=16, stages=2).freeze()  # train it first in practice
    target = ConvTargetEncoder(cfg.image_size, feature_dim=16, stages=2)
    text = HashingInstructionEncoder(embed_dim=16)
    encoders = TensorDictSequential(
        TensorDictModule(vae.encode, in_keys=[K.HISTORY_IMAGE_KEY], out_keys=[K.HISTORY_LATENT_KEY]),
        TensorDictModule(vae.encode, in_keys=[K.FUTURE_IMAGE_KEY], out_keys=[K.FUTURE_LATENT_KEY]),
        TensorDictModule(TransitionTargets(target), in_keys=[K.IMAGE_KEY, K.FUTURE_IMAGE_KEY],
                         out_keys=[K.TRANSITION_FEATURES_KEY]),
        TensorDictModule(InstructionEmbedding(text), in_keys=[K.INSTRUCTION_KEY],
                         out_keys=[K.INSTRUCTION_EMBEDDING_KEY]),
    )

    # -- world model: aggregator -> tokenizer -> model, one TensorDictSequential -----------------
    aggregator = HistoryActionAggregator(dataset.manifest.arm_mask, cfg.intervals)
    endpoints = aggregator(windows.sample(256))[K.AGGREGATED_ACTION_KEY]
    tokenizer = FASTActionTokenizer.fit(endpoints.flatten(0, 1), vocab_size=cfg.dictionary_size,
                                        max_tokens=cfg.max_tokens)
    model = AEDWorldActionModel.from_config(cfg, action_dim=dataset.manifest.action_dim,
                                            state_dim=dataset.manifest.state_dim, latent_channels=8,
                                            latent_tokens=vae.latent_tokens(), vocab_size=tokenizer.vocab_size,
                                            text_dim=16, transition_dim=target.feature_dim)
    world_model = TensorDictSequential(aggregator, ActionTokenizerModule(tokenizer), model)

    # -- losses and optimiser ------------------------------------------------------------------
    loss = make_aed_loss(world_model, LossConfig(), transition_predictor=model.transition_predictor)
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for step in range(steps):
        with torch.no_grad():
            batch = encoders(buffer.sample())
        terms = loss(batch)
        optimiser.zero_grad()
        total_loss(terms).backward()
        optimiser.step()
        if step % 5 == 0 or step == steps - 1:
            print(f"step {step:3d}  " + "  ".join(f"{k}={v.item():.4f}" for k, v in sorted(terms.items())
                                                  if k.startswith("loss_")))
    return {k: v.item() for k, v in terms.items() if k.startswith("loss_")}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="a new directory for the synthetic dataset")
    parser.add_argument("--steps", type=int, default=20, help="optimiser steps")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.out, steps=args.steps, batch_size=args.batch_size, seed=args.seed)
