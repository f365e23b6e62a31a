"""Training windows around a time ``t``: past actions and frames, future chunk and frames.

Everything is index arithmetic: for a batch of rows the window indices are
``row + offsets`` clamped to the row's episode, then one gather per key.
Extra per-step tensors (frozen latents, MT features, token ids, ...) ride
along through :class:`WindowFeature`: the same indices gather them.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict.utils import NestedKey
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torchrl.envs import Transform

from aed_rl.data.dataset import DemonstrationDataset
from aed_rl.data.normalization import MinMaxNormalizer
from aed_rl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    EPISODE_ID_KEY,
    FUTURE_IMAGE_KEY,
    FUTURE_IS_PAD_KEY,
    HISTORY_ACTION_KEY,
    HISTORY_ACTION_VALID_KEY,
    HISTORY_IMAGE_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
)

__all__ = ["WindowFeature", "WindowSampler", "WindowTransform", "WINDOW_SPANS"]

#: Which rows a :class:`WindowFeature` gathers for a window at ``t``
#: (``k = H_h / V``; frames are clamped to the episode like the images):
#:
#: - ``"step"``: row ``t`` -> ``(B, *f)``;
#: - ``"task"``: row ``task_id`` of a per-task tensor -> ``(B, *f)``;
#: - ``"history"``: frames ``t - V k, ..., t`` -> ``(B, V+1, *f)``;
#: - ``"future"``: frames ``t + k, ..., t + V k`` -> ``(B, V, *f)``;
#: - ``"transition"``: frames ``t, t + k, ..., t + V k`` -> ``(B, V+1, *f)``.
WINDOW_SPANS = ("step", "task", "history", "future", "transition")


@dataclass(frozen=True)
class WindowFeature:
    """A tensor gathered into every window under ``key``.

    Args:
        key: where the window holds it.
        values: ``(N, *f)`` one row per dataset step (``(n_tasks, *f)`` for ``span="task"``).
        span: one of :data:`WINDOW_SPANS`.

    Examples:
        >>> import tempfile, torch
        >>> from aed_rl.data.synthetic import write_synthetic_dataset
        >>> dataset = write_synthetic_dataset(tempfile.mkdtemp() + "/ds")
        >>> latents = WindowFeature(("history", "latent"), torch.randn(len(dataset), 6, 8), "history")
        >>> sampler = WindowSampler(dataset, history=8, intervals=4, horizon=8, features=[latents])
        >>> sampler.sample(3)["history", "latent"].shape
        torch.Size([3, 5, 6, 8])
    """

    key: NestedKey
    values: torch.Tensor
    span: str

    def __post_init__(self) -> None:
        if self.span not in WINDOW_SPANS:
            raise ValueError(f"WindowFeature {self.key!r}: span={self.span!r}; expected one of {WINDOW_SPANS}")
        if not isinstance(self.values, torch.Tensor) or self.values.ndim < 1:
            raise TypeError(f"WindowFeature {self.key!r}: values must be a tensor (N, ...), got {type(self.values)}")


class WindowSampler:
    """Builds training windows from a :class:`DemonstrationDataset`.

    For a row at time ``t`` of an episode ``[s, e)`` (``k = history // intervals``):

    - ``HISTORY_ACTION_KEY`` ``float (B, H_h, d_f)``: normalised actions
      ``t-H_h .. t-1``, zeros before the episode start;
      ``HISTORY_ACTION_VALID_KEY`` ``bool (B, H_h)`` says which exist;
    - ``HISTORY_IMAGE_KEY`` ``uint8 (B, V+1, 3, S, W)``: frames ``t-V*k, ..., t-k, t``
      (the first frame repeated before the start);
    - ``ACTION_CHUNK_KEY`` ``float (B, H, d_f)``: normalised actions ``t .. t+H-1``,
      the last action repeated past the end, where ``ACTION_IS_PAD_KEY``
      ``bool (B, H)`` is True;
    - ``FUTURE_IMAGE_KEY`` ``uint8 (B, V, 3, S, W)``: frames ``t+k, ..., t+V*k``
      (the last frame repeated past the end);
    - ``FUTURE_IS_PAD_KEY`` ``bool (B, V)``: which future frames lie past the end;
    - every :class:`WindowFeature` under its key (see :data:`WINDOW_SPANS`);
    - ``IMAGE_KEY`` ``uint8 (B, 3, S, W)``, ``STATE_KEY`` ``float (B, d_s)``,
      ``TASK_ID_KEY``, ``EPISODE_ID_KEY``, ``STEP_KEY`` ``int64 (B,)`` at ``t``;
      ``INSTRUCTION_KEY`` (B strings) when ``with_instruction``.

    Frames are views into one gathered ``(B, 2V+1, ...)`` tensor (current
    frame included), so they cost one copy. Actions are min–max normalised
    with the manifest's statistics (``dataset.normalizer.unnormalize`` undoes it) unless
    ``normalizer`` is given.

    Args:
        dataset: the dataset.

    Keyword Args:
        history: ``H_h`` past actions (default 32).
        intervals: ``V`` history intervals / future frames (default 8).
        horizon: ``H`` actions in the chunk (default 32).
        with_images: gather frames (default True).
        with_instruction: add the instruction strings (default True).
        features: extra tensors to gather (:class:`WindowFeature`); one
            whose key is a built-in key (e.g. ``STATE_KEY`` normalised)
            replaces it.
        normalizer: the actions' min–max statistics (default ``dataset.normalizer``; another dataset's
            when windows of two datasets train one model).

    Examples:
        >>> import tempfile
        >>> from aed_rl.data.synthetic import write_synthetic_dataset
        >>> dataset = write_synthetic_dataset(tempfile.mkdtemp() + "/ds")
        >>> sampler = WindowSampler(dataset, history=8, intervals=4, horizon=8)
        >>> batch = sampler.sample(64)
        >>> batch["history", "image"].shape, batch["vla_action", "chunk"].shape
        (torch.Size([64, 5, 3, 16, 32]), torch.Size([64, 8, 4]))
        >>> raw = dataset.normalizer.unnormalize(batch["vla_action", "chunk"])
    """

    def __init__(
        self,
        dataset: DemonstrationDataset,
        *,
        history: int = 32,
        intervals: int = 8,
        horizon: int = 32,
        with_images: bool = True,
        with_instruction: bool = True,
        features: Sequence[WindowFeature] = (),
        normalizer: MinMaxNormalizer | None = None,
    ) -> None:
        for name, value in (("history", history), ("intervals", intervals), ("horizon", horizon)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"WindowSampler: {name} must be a positive int, got {value!r}")
        if history % intervals:
            raise ValueError(f"WindowSampler: history={history} must be divisible by intervals={intervals}")
        self.dataset = dataset
        self.history, self.intervals, self.horizon = history, intervals, horizon
        self.interval = history // intervals
        self.with_images, self.with_instruction = with_images, with_instruction
        # plain tensors over the mapped files (open_memmap): index_select reads only the rows asked for
        steps = {key: dataset.steps.get(key)
                 for key in (ACTION_KEY, STATE_KEY, TASK_ID_KEY, EPISODE_ID_KEY, STEP_KEY, IMAGE_KEY)}
        # Small per-row arrays live in RAM; frames stay memmapped.
        starts = torch.tensor([ep["start"] for ep in dataset.manifest.episodes])
        lengths = torch.tensor([ep["length"] for ep in dataset.manifest.episodes])
        self._episode_start = starts
        self._row_start = torch.repeat_interleave(starts, lengths)
        self._row_last = torch.repeat_interleave(starts + lengths - 1, lengths)
        self.normalizer = dataset.normalizer if normalizer is None else normalizer
        self._actions = self.normalizer.normalize(steps[ACTION_KEY].clone())
        self._states = steps[STATE_KEY].clone()
        self._task_ids = steps[TASK_ID_KEY].clone()
        self._episode_ids = steps[EPISODE_ID_KEY].clone()
        self._step_ids = steps[STEP_KEY].clone()
        self._images = steps[IMAGE_KEY]
        self._action_offsets = torch.arange(-history, horizon)
        self._frame_offsets = torch.arange(-intervals, intervals + 1) * self.interval
        num_tasks = len(dataset.manifest.tasks)
        for feature in features:
            rows = num_tasks if feature.span == "task" else len(dataset)
            if feature.values.shape[0] != rows:
                raise ValueError(f"WindowSampler: feature {feature.key!r} has {feature.values.shape[0]} rows, "
                                 f"expected {rows} ({'tasks' if feature.span == 'task' else 'dataset steps'})")
        self.features = tuple(features)

    def __len__(self) -> int:
        return len(self.dataset)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDictBase:
        """Windows at ``batch_size`` rows drawn uniformly over all steps."""
        return self(torch.randint(len(self), (batch_size,), generator=generator))

    def rows(self, episode_id: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """Global row indices ``(B,)`` of ``(episode_id, step)`` pairs."""
        return self._episode_start[episode_id] + step

    def __call__(self, index: torch.Tensor) -> TensorDictBase:
        """Windows at global rows ``index`` ``(B,)`` (long)."""
        index = torch.as_tensor(index)
        if index.ndim != 1 or index.dtype != torch.int64:
            raise ValueError(f"WindowSampler: index must be a 1-D int64 tensor, got {index.dtype} {tuple(index.shape)}")
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= len(self)):
            raise ValueError(f"WindowSampler: index out of range [0, {len(self)})")
        first = self._row_start[index].unsqueeze(-1)
        last = self._row_last[index].unsqueeze(-1)
        rows = index.unsqueeze(-1)

        wanted = rows + self._action_offsets
        actions = self._actions.index_select(0, wanted.clamp(first, last).flatten()).view(*wanted.shape, -1)
        history_valid = wanted[:, :self.history] >= first
        history_actions = actions[:, :self.history] * history_valid.unsqueeze(-1)
        out = TensorDict(
            {
                HISTORY_ACTION_KEY: history_actions,
                HISTORY_ACTION_VALID_KEY: history_valid,
                ACTION_CHUNK_KEY: actions[:, self.history:],
                ACTION_IS_PAD_KEY: wanted[:, self.history:] > last,
                STATE_KEY: self._states[index],
                TASK_ID_KEY: self._task_ids[index],
                EPISODE_ID_KEY: self._episode_ids[index],
                STEP_KEY: self._step_ids[index],
            },
            batch_size=index.shape,
        )
        V = self.intervals
        frame_wanted = rows + self._frame_offsets
        frame_rows = frame_wanted.clamp(first, last)
        out.set(FUTURE_IS_PAD_KEY, frame_wanted[:, V + 1:] > last)
        for feature in self.features:
            out.set(feature.key, self._gather(feature, index, frame_rows))
        if self.with_images:
            frames = self._images.index_select(0, frame_rows.flatten()).view(*frame_rows.shape, *self._images.shape[1:])
            out.set(HISTORY_IMAGE_KEY, frames[:, :V + 1])
            out.set(IMAGE_KEY, frames[:, V])
            out.set(FUTURE_IMAGE_KEY, frames[:, V + 1:])
        if self.with_instruction:
            instructions = self.dataset.manifest.instructions
            out.set(INSTRUCTION_KEY, NonTensorStack(*(instructions[i] for i in self._task_ids[index].tolist())))
        return out

    def _gather(self, feature: WindowFeature, index: torch.Tensor, frame_rows: torch.Tensor) -> torch.Tensor:
        values, V = feature.values, self.intervals
        if feature.span == "step":
            return values.index_select(0, index)
        if feature.span == "task":
            return values.index_select(0, self._task_ids[index])
        picked = {"history": frame_rows[:, :V + 1], "future": frame_rows[:, V + 1:], "transition": frame_rows[:, V:]}
        wanted = picked[feature.span]
        return values.index_select(0, wanted.flatten()).view(*wanted.shape, *values.shape[1:])


class WindowTransform(Transform):
    """Replay-buffer transform: rows sampled from the dataset storage -> training windows.

    It reads ``EPISODE_ID_KEY`` and ``STEP_KEY`` of the sampled rows (they are
    in every stored step) and returns the :class:`WindowSampler` window.

    Args:
        sampler: the :class:`WindowSampler` of the dataset the buffer reads.

    Examples:
        >>> import tempfile
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> from aed_rl.data.synthetic import write_synthetic_dataset
        >>> dataset = write_synthetic_dataset(tempfile.mkdtemp() + "/ds")
        >>> rb = TensorDictReplayBuffer(storage=dataset.storage(), batch_size=16,
        ...     transform=WindowTransform(WindowSampler(dataset)))
        >>> rb.sample()["vla_action", "chunk"].shape
        torch.Size([16, 32, 4])
    """

    def __init__(self, sampler: WindowSampler) -> None:
        super().__init__(in_keys=[EPISODE_ID_KEY, STEP_KEY], out_keys=[])
        self.sampler = sampler

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = self.sampler.rows(tensordict.get(EPISODE_ID_KEY), tensordict.get(STEP_KEY))
        return self.sampler(index.reshape(-1)).reshape(tensordict.shape)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(next_tensordict)
