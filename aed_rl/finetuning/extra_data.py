"""Training windows of data gathered after training (labelled learner rollouts, fresh demonstrations),
mixed with the demonstrations a run was trained on.

A fine-tuned model must read new data exactly as it read its own: with the run's frozen stages (its VAE,
its FAST tokenizer, its MT target encoder, its instruction embeddings) and its normalisation (the
demonstrations' min–max statistics of actions and states). :func:`frozen_stages` applies them to another
dataset of the same tasks; :func:`extra_window_sampler` builds its windows.

On a dataset of labelled rollouts (``manifest.label_horizon > 0``) a window exists at each labelled step
``t`` only, and holds the learner's own past: its executed actions ``t-H_h .. t-1`` and its frames
``t - V k .. t``, the history its policy saw. The action target is the expert's chunk from the state at
``t`` (``ACTION_CHUNK_KEY``, padded where the expert's episode ended: ``ACTION_IS_PAD_KEY``). The learner's
future frames do not follow the expert's chunk, so every future frame is marked padded
(``FUTURE_IS_PAD_KEY`` True): the video flow-matching term and the MT term see nothing of these windows
(lambda_v = 0 on labelled windows), the action term all of it.

:func:`mixed_buffer` draws each batch from the demonstrations and the extra data at a set ratio
(TorchRL's ``ReplayBufferEnsemble``).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torchrl.data import RandomSampler, ReplayBufferEnsemble, TensorDictReplayBuffer, TensorStorage
from torchrl.envs.transforms import Compose
from tqdm.auto import tqdm

from aed_rl.data import DemonstrationDataset, HistoryDropout, MinMaxNormalizer, WindowFeature, WindowSampler, WindowTransform
from aed_rl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    EPISODE_ID_KEY,
    EXPERT_CHUNK_KEY,
    EXPERT_CHUNK_VALID_KEY,
    FUTURE_IS_PAD_KEY,
    IMAGE_KEY,
    INSTRUCTION_EMBEDDING_KEY,
    STATE_KEY,
    STEP_KEY,
)
from aed_rl.modules import AggregationMode, ConvTargetEncoder
from aed_rl.trainers import PreparedStages, TrainConfig
from aed_rl.trainers.stages import history_inputs

__all__ = ["check_same_layout", "frozen_stages", "extra_window_sampler", "window_rows", "extra_buffer", "mixed_buffer"]


def check_same_layout(dataset: DemonstrationDataset, demos: DemonstrationDataset) -> None:
    """Raise ``ValueError`` unless ``dataset`` has ``demos``' tasks, instructions, cameras and sizes (what a model
    trained on ``demos`` can read)."""
    ours, theirs = dataset.manifest, demos.manifest
    for name in ("tasks", "instructions", "cameras", "image_size", "action_dim", "state_dim", "arm_mask"):
        if getattr(ours, name) != getattr(theirs, name):
            raise ValueError(f"{dataset.path}: its {name} {getattr(ours, name)!r} differ from those of the "
                             f"demonstrations {demos.path} ({getattr(theirs, name)!r}); a fine-tuned model reads "
                             "data of its own tasks, cameras and sizes only")


@torch.no_grad()
def frozen_stages(dataset: DemonstrationDataset, demos: DemonstrationDataset, cfg: TrainConfig,
                  prepared: PreparedStages, batch_size: int = 256) -> PreparedStages:
    """The run's stages (``prepared``, of ``demos``), frozen, applied to ``dataset``: its history's dictionary
    input (``demos``' action normalisation, the run's tokenizer), its frames' latents and MT targets (the run's
    VAE and target encoder), the run's instruction embeddings.

    Raises:
        ValueError: ``dataset`` is of other tasks, cameras or sizes than ``demos``.
    """
    check_same_layout(dataset, demos)
    inputs = history_inputs(dataset, cfg, normalizer=demos.normalizer)
    ids = mask = aggregated = None
    if cfg.aggregation_mode() is AggregationMode.MLP:
        aggregated = inputs
    else:
        ids, mask = prepared.tokenizer.encode(inputs)
    fc = cfg.features
    target = (ConvTargetEncoder(dataset.manifest.image_size, feature_dim=fc.target_dim, stages=fc.target_stages,
                                seed=cfg.seed) if fc.target_encoder == "conv" else None)
    frames = dataset.steps.get(IMAGE_KEY)
    latents, targets = [], []
    for i in tqdm(range(0, len(frames), batch_size), desc="frozen stages", disable=not cfg.progress, leave=False):
        chunk = frames[i:i + batch_size]
        latents.append(prepared.vae.encode(chunk))
        if target is not None:
            targets.append(target(chunk))
    latents = torch.cat(latents)
    return dataclasses.replace(prepared, token_ids=ids, token_mask=mask, aggregated_actions=aggregated,
                               latents=latents, targets=torch.cat(targets) if targets else latents)


def extra_window_sampler(dataset: DemonstrationDataset, demos: DemonstrationDataset, cfg: TrainConfig,
                         stages: PreparedStages, states: MinMaxNormalizer) -> WindowSampler:
    """Windows of ``dataset`` with the keys of the run's own (:func:`~aed_rl.trainers.make_window_sampler`),
    normalised by ``demos``' statistics (``states``: its state normaliser); a labelled dataset's target is
    the expert's chunk and its future frames are all padded (see the module docstring).

    Args:
        stages: :func:`frozen_stages` of ``dataset``.
    """
    mc = cfg.model_config()
    features = [
        WindowFeature(INSTRUCTION_EMBEDDING_KEY, stages.instructions, "task"),
        WindowFeature(STATE_KEY, states.normalize(dataset.steps.get(STATE_KEY).float()), "step"),
        *cfg.kind().window_features(cfg, stages),
    ]
    horizon = dataset.manifest.label_horizon
    if horizon:
        if horizon != mc.horizon:
            raise ValueError(f"{dataset.path}: expert labels of {horizon} steps, the model predicts "
                             f"model.horizon={mc.horizon}")
        valid = dataset.steps.get(EXPERT_CHUNK_VALID_KEY).clone()
        chunk = demos.normalizer.normalize(dataset.steps.get(EXPERT_CHUNK_KEY).clone())
        features += [WindowFeature(ACTION_CHUNK_KEY, chunk * valid[..., None], "step"),
                     WindowFeature(ACTION_IS_PAD_KEY, ~valid, "step"),
                     WindowFeature(FUTURE_IS_PAD_KEY, torch.ones(len(dataset), mc.intervals, dtype=torch.bool),
                                   "step")]
    return WindowSampler(dataset, history=mc.history, intervals=mc.intervals, horizon=mc.horizon,
                         with_images=False, with_instruction=False, features=features, normalizer=demos.normalizer)


def window_rows(dataset: DemonstrationDataset, *, solved_only: bool = False) -> torch.Tensor:
    """``long [n]``: the rows that are training windows (a labelled dataset's labelled steps; every step);
    ``solved_only``: only those of the episodes that reached a success."""
    if not dataset.manifest.label_horizon:
        rows = torch.arange(len(dataset))
    else:
        rows = dataset.steps.get(EXPERT_CHUNK_VALID_KEY)[:, 0].nonzero().squeeze(-1)
    if solved_only:
        rows = rows[dataset.solved_episodes()[dataset.steps.get(EPISODE_ID_KEY)[rows]]]
    return rows


def extra_buffer(dataset: DemonstrationDataset, sampler: WindowSampler, batch_size: int, *,
                 history_dropout: HistoryDropout | None = None, solved_only: bool = False) -> TensorDictReplayBuffer:
    """``TensorDictReplayBuffer`` over ``dataset``'s :func:`window_rows` (``solved_only``: of its solved
    episodes) -> training windows (then ``history_dropout``), as :func:`~aed_rl.trainers.make_training_buffer`
    over the demonstrations.

    Raises:
        ValueError: ``dataset`` has no training window (no labelled step, or no solved episode).
    """
    rows = window_rows(dataset, solved_only=solved_only)
    if not len(rows):
        raise ValueError(f"{dataset.path}: no {'solved episode' if solved_only else 'labelled step'}, so no "
                         "training window")
    steps = dataset.steps.select(EPISODE_ID_KEY, STEP_KEY)[rows]
    transform = WindowTransform(sampler)
    return TensorDictReplayBuffer(storage=TensorStorage(TensorDict(steps.to_dict(), batch_size=[len(rows)])),
                                  sampler=RandomSampler(), batch_size=batch_size,
                                  transform=transform if history_dropout is None else Compose(transform, history_dropout))


def mixed_buffer(demos: TensorDictReplayBuffer, extra: Sequence[TensorDictReplayBuffer], *, demo_fraction: float,
                 batch_size: int, slices: int = 8) -> ReplayBufferEnsemble:
    """Batches of ``batch_size`` windows, ``slices`` slices each drawn from one buffer: the demonstrations with
    probability ``demo_fraction``, else an ``extra`` buffer in proportion to its windows.

    A batch is ``[slices, batch_size // slices]`` (the losses flatten it); its demonstration share is
    ``demo_fraction`` in expectation.

    Raises:
        ValueError: ``demo_fraction`` outside ``[0, 1)``, no extra buffer, or ``batch_size`` not a multiple
            of ``slices``.
    """
    if not 0.0 <= demo_fraction < 1.0:
        raise ValueError(f"mixed_buffer: demo_fraction={demo_fraction} must lie in [0, 1)")
    if not extra:
        raise ValueError("mixed_buffer: no extra buffer to mix with the demonstrations")
    if batch_size % slices:
        raise ValueError(f"mixed_buffer: batch_size={batch_size} must be a multiple of slices={slices}")
    sizes = torch.tensor([len(buffer) for buffer in extra], dtype=torch.float64)
    p = [demo_fraction, *((1 - demo_fraction) * sizes / sizes.sum()).tolist()]
    return ReplayBufferEnsemble(demos, *extra, p=p, num_buffer_sampled=slices, batch_size=batch_size)
