"""A trained checkpoint with the training windows it learned from, for the analyses.

:func:`load_checkpoint_windows` rebuilds the world model (:func:`~aed_rl.trainers.load_policy`)
and the trainer's window pipeline (:func:`~aed_rl.trainers.make_window_sampler`)
over a demonstration dataset, with the checkpoint's own frozen products:

- the dataset's actions are normalised with the checkpoint's statistics (not
  the dataset's own), so the history's FAST ids are the ones the model's
  dictionary looks up even on another dataset of the same tasks;
- the ids are its FAST tokenizer's encoding of every step's aggregated
  history (stage a, :func:`~aed_rl.trainers.stages.history_inputs`, in the
  run's ``aggregation_mode()``); an MLP-encoding run gets the aggregated
  actions instead;
- the latents and MT targets are stage c's, computed with the checkpoint's
  frozen VAE (found in the dataset's stage cache when training left them
  there, otherwise computed and cached there, as training would);
- the instruction embeddings are the checkpoint's.
"""
from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase

from aed_rl.data import DemonstrationDataset, MinMaxNormalizer, WindowSampler
from aed_rl.keys import STEP_KEY, TASK_ID_KEY
from aed_rl.modules import AEDWorldActionModel, AggregationMode, FASTActionTokenizer
from aed_rl.trainers import CheckpointError, PreparedStages, StageCache, TrainConfig, load_checkpoint, load_policy
from aed_rl.trainers import make_window_sampler
from aed_rl.trainers.overrides import config_from_dict
from aed_rl.trainers.stage_cache import fingerprint
from aed_rl.trainers.stages import feature_stage, history_inputs

__all__ = ["CheckpointWindows", "load_checkpoint_windows"]


@dataclass
class CheckpointWindows:
    """A checkpoint's world model and its training windows (``N`` dataset steps, one window per step).

    Attributes:
        path: the checkpoint file.
        step: optimiser steps the checkpoint was trained for.
        config: the run's :class:`~aed_rl.trainers.TrainConfig`.
        model: the world model, in eval mode.
        tokenizer: its FAST tokenizer (``None`` for the MLP encoding).
        dataset: the dataset (actions normalised with the checkpoint's statistics).
        prepared: ids ``[N, V, M]`` (or aggregated actions ``[N, V, d_f]``), latents ``[N, R, c_z]``,
            MT targets ``[N, B_z, d_z]`` of every step.
        sampler: the trainer's :class:`~aed_rl.data.WindowSampler` over them.
    """

    path: Path
    step: int
    config: TrainConfig
    model: AEDWorldActionModel
    tokenizer: FASTActionTokenizer | None
    dataset: DemonstrationDataset
    prepared: PreparedStages
    sampler: WindowSampler

    @property
    def tasks(self) -> list[str]:
        """The dataset's task names (``task_id`` indexes them)."""
        return list(self.dataset.manifest.tasks)

    @property
    def task_ids(self) -> torch.Tensor:
        """``long [N]``: each step's task."""
        return self.dataset.steps.get(TASK_ID_KEY)

    @property
    def trained_with_mt(self) -> bool:
        """Whether the run trained the motion-aware transition loss."""
        return self.config.loss_config().transition

    def full_history_rows(self) -> torch.Tensor:
        """``long [n]``: the steps whose ``H_h`` past actions all lie inside their episode."""
        steps = self.dataset.steps.get(STEP_KEY)
        return (steps >= self.config.model_config().history).nonzero().squeeze(-1)

    def select_rows(self, per_task: int, *, seed: int = 0) -> torch.Tensor:
        """Up to ``per_task`` full-history steps of each task, drawn without replacement, ``long [n]`` sorted."""
        if per_task < 1:
            raise ValueError(f"select_rows: per_task must be >= 1, got {per_task}")
        rows = self.full_history_rows()
        tasks = self.task_ids[rows]
        generator = torch.Generator().manual_seed(seed)
        picked = []
        for task in tasks.unique().tolist():
            candidates = rows[tasks == task]
            picked.append(candidates[torch.randperm(len(candidates), generator=generator)[:per_task]])
        return torch.cat(picked).sort().values if picked else rows

    def windows(self, rows: torch.Tensor, batch_size: int = 64) -> Iterator[TensorDictBase]:
        """The training windows at ``rows``, ``batch_size`` at a time (see :mod:`aed_rl.trainers.training_buffer`)."""
        for i in range(0, len(rows), batch_size):
            yield self.sampler(rows[i:i + batch_size])


def _normalizer(low: torch.Tensor, scale: torch.Tensor) -> MinMaxNormalizer:
    return MinMaxNormalizer(low, low + scale, scale_floor=1e-12)


def _check_dataset(dataset: DemonstrationDataset, deploy: dict, path: Path) -> None:
    manifest, dims = dataset.manifest, deploy["dims"]
    expected = {"action_dim": dims["action_dim"], "state_dim": dims["state_dim"], "image_size": deploy["image_size"],
                "arm_mask": list(deploy["arm_mask"]), "cameras": list(deploy["cameras"])}
    for name, value in expected.items():
        found = getattr(manifest, name)
        if (list(found) if isinstance(value, list) else found) != value:
            raise ValueError(f"{dataset.path / 'manifest.json'}: {name} is {found!r}, but checkpoint {path} was "
                             f"trained on {value!r}; analyse it on a dataset of the same robot and cameras")


def load_checkpoint_windows(checkpoint: str | os.PathLike, dataset: str | os.PathLike | None = None
                            ) -> CheckpointWindows:
    """The checkpoint's model and the trainer's windows over ``dataset`` (default: the one it was trained on).

    Raises:
        FileNotFoundError: no checkpoint or dataset there.
        CheckpointError: not a trained aed_rl checkpoint (no ``config`` or deployment entries).
        ValueError: the dataset's dimensions, arm mask or cameras differ from the checkpoint's.
    """
    path = Path(checkpoint)
    state = load_checkpoint(path)
    if not isinstance(state.get("config"), dict):
        raise CheckpointError(f"{path} has no 'config' entry (the run's TrainConfig): not written by "
                              "aed_rl.trainers.train")
    config = config_from_dict(TrainConfig, state["config"], f"{path}: config")
    policy = load_policy(path)
    deploy = state["deployment"]
    root = Path(dataset if dataset is not None else config.dataset)
    if not (root / "manifest.json").is_file():
        raise FileNotFoundError(f"dataset {root} not found (no manifest.json); pass the dataset directory "
                                f"the checkpoint was trained on")
    data = DemonstrationDataset(root)
    _check_dataset(data, deploy, path)
    data.normalizer = _normalizer(deploy["action_min"], deploy["action_scale"])

    history = history_inputs(data, config)
    tokenizer = ids = mask = aggregated = None
    if config.aggregation_mode() is AggregationMode.MLP:
        aggregated = history
    else:
        tokenizer = FASTActionTokenizer.from_state_dict(deploy["tokenizer"], source=str(path))
        ids, mask = tokenizer.encode(history)
    vae_key = state.get("fingerprints", {}).get("vae") or fingerprint("checkpoint-vae", str(path), state["step"])
    cache = StageCache(config.cache_dir or root / "cache")
    latents, targets, _, _ = feature_stage(data, config, cache, policy.vae, vae_key)
    instructions = policy.instruction_encoder(list(data.manifest.instructions))
    prepared = PreparedStages(tokenizer=tokenizer, token_ids=ids, token_mask=mask, vae=policy.vae, latents=latents,
                              targets=targets, instructions=instructions, aggregated_actions=aggregated,
                              fingerprints=dict(state.get("fingerprints", {})))
    states = _normalizer(deploy["state_min"], deploy["state_scale"])
    return CheckpointWindows(path=path, step=int(state["step"]), config=config, model=policy.model.eval(),
                             tokenizer=tokenizer, dataset=data, prepared=prepared,
                             sampler=make_window_sampler(data, config, prepared, states))
