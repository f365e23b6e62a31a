"""The TorchRL replay buffer that feeds world-model training.

A ``TensorDictReplayBuffer`` over the dataset's storage (only the episode id
and step of each row: all the window needs) with a ``RandomSampler`` and a
:class:`~aed_rl.data.WindowTransform` that turns sampled rows into training
windows. The window gathers, by the same index arithmetic, the cached frozen
products of the stages. A batch holds (``B`` windows):

=================================  ===================================  =============================
key                                shape                                from
=================================  ===================================  =============================
``HISTORY_LATENT_KEY``             ``(B, V+1, R, c_z)``                 VAE latents, frames t-Vk..t
``FUTURE_LATENT_KEY``              ``(B, V, R, c_z)``                   VAE latents, frames t+k..t+Vk
``FUTURE_IS_PAD_KEY``              ``bool (B, V)``                      past the episode end
``TRANSITION_FEATURES_KEY``        ``(B, V+1, B_z, d_z)``               MT targets, frames t..t+Vk
``TOKEN_IDS_KEY``/``_MASK_KEY``    ``(B, V, M)``                        FAST ids of the history
``AGGREGATED_ACTION_KEY``          ``(B, V, d_f)``                      its endpoints (MLP, no ids)
``INSTRUCTION_EMBEDDING_KEY``      ``(B, T_c, d_c)``                    per task
``STATE_KEY``                      ``(B, d_s)``                         min-max normalised proprio
``ACTION_CHUNK_KEY``/``_IS_PAD``   ``(B, H, d_f)`` / ``(B, H)``         normalised actions t..t+H-1
``HISTORY_ACTION_KEY``             ``(B, H_h, d_f)``                    normalised actions before t
=================================  ===================================  =============================

The latents, MT targets and the history's dictionary input (token ids, or
aggregated actions for ``model.action_encoding="mlp"``: stage a's
:meth:`~aed_rl.trainers.PreparedStages.history_features`) are the AED
model's; a baseline (``TrainConfig.policy``) gets ``CURRENT_LATENT_KEY``
``(B, R, c_z)`` (VAE latents of frame t) in their place, from the same windows.

Any TorchRL buffer whose samples carry these keys can feed the trainer
instead (e.g. an ``OfflineToOnlineReplayBuffer`` whose online part is
windowed the same way).

With ``TrainConfig.history_dropout`` a :class:`~aed_rl.data.HistoryDropout`
follows the window transform: that fraction of the windows gets the empty
history of an episode's first step (:func:`empty_history`).
"""
from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.data import RandomSampler, TensorDictReplayBuffer
from torchrl.envs.transforms import Compose

from aed_rl.data import (
    DemonstrationDataset,
    HistoryDropout,
    MinMaxNormalizer,
    WindowFeature,
    WindowSampler,
    WindowTransform,
)
from aed_rl.keys import EPISODE_ID_KEY, INSTRUCTION_EMBEDDING_KEY, STATE_KEY, STEP_KEY
from aed_rl.trainers.configuration import TrainConfig

__all__ = ["empty_history", "make_history_dropout", "make_window_sampler", "make_training_buffer", "state_normalizer"]


def state_normalizer(dataset: DemonstrationDataset) -> MinMaxNormalizer:
    """Min-max statistics of the dataset's proprio (constant dims get the floor)."""
    return MinMaxNormalizer.from_data(dataset.steps.get(STATE_KEY).float(),
                                      scale_floor=dataset.manifest.action_scale_floor)


def make_window_sampler(dataset: DemonstrationDataset, cfg: TrainConfig, prepared,
                        states: MinMaxNormalizer) -> WindowSampler:
    """Windows with the instruction embeddings, the normalised state and what ``cfg.policy`` trains on
    (:meth:`~aed_rl.trainers.policy_kinds.PolicyKind.window_features`; AED's: the stages' latents, MT targets,
    token ids or aggregated actions; a baseline's: the current frame's latents)."""
    mc = cfg.model_config()
    raw_states = dataset.steps.get(STATE_KEY).float()
    features = [
        WindowFeature(INSTRUCTION_EMBEDDING_KEY, prepared.instructions, "task"),
        WindowFeature(STATE_KEY, states.normalize(raw_states), "step"),
        *cfg.kind().window_features(cfg, prepared),
    ]
    return WindowSampler(dataset, history=mc.history, intervals=mc.intervals, horizon=mc.horizon,
                         with_images=False, with_instruction=False, features=features)


def empty_history(dataset: DemonstrationDataset, features: dict[NestedKey, torch.Tensor]
                  ) -> dict[NestedKey, torch.Tensor]:
    """The dictionary input of an episode's first step (no past actions), by key, from the per-step
    ``features`` ``[N, ...]`` (``PreparedStages.history_features()``); every episode must agree on it."""
    starts = (dataset.steps.get(STEP_KEY) == 0).nonzero().squeeze(-1)
    if not len(starts):
        raise ValueError(f"{dataset.path}: no episode has a step 0, so there is no empty history to drop to")
    empty = {}
    for key, values in features.items():
        first = values[starts]
        if not (first == first[:1]).all():
            raise ValueError(f"history features {key!r}: the episodes' first steps differ, so no single "
                             "empty history exists (was the dictionary input computed from the actions alone?)")
        empty[key] = first[0]
    return empty


def make_history_dropout(cfg: TrainConfig, model: torch.nn.Module, dataset: DemonstrationDataset,
                         prepared) -> HistoryDropout | None:
    """``cfg.history_dropout`` over the history ``model`` reads (its ``history_keys``), to the empty history of
    ``dataset``'s episode starts (``prepared``: its stages); ``None`` when off or when the model reads none
    (vision-only, -AED: nothing to drop)."""
    keys = model.history_keys if cfg.history_dropout else []
    if not keys:
        return None
    features = prepared.history_features()
    return HistoryDropout(empty_history(dataset, {key: features[key] for key in keys}), cfg.history_dropout)


def make_training_buffer(dataset: DemonstrationDataset, sampler: WindowSampler, batch_size: int, *,
                         history_dropout: HistoryDropout | None = None) -> TensorDictReplayBuffer:
    """``TensorDictReplayBuffer`` over the dataset's (episode id, step) rows -> training windows
    (then ``history_dropout``, when given).

    Sampling draws from the global torch RNG, so a seeded (or resumed) run is reproducible.
    """
    transform = WindowTransform(sampler)
    return TensorDictReplayBuffer(
        storage=dataset.storage(keys=[EPISODE_ID_KEY, STEP_KEY]),
        sampler=RandomSampler(),
        batch_size=batch_size,
        transform=transform if history_dropout is None else Compose(transform, history_dropout),
    )
