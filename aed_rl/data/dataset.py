"""Demonstration datasets on disk: a memmapped step TensorDict plus a JSON manifest.

Layout of a dataset directory::

    manifest.json          DatasetManifest, written last and atomically (with each step file's SHA-256)
    steps/                 TorchRL ``LazyMemmapStorage`` (tensordict memmap: meta.json + .memmap files)

Loading checks every step file against its recorded shape and dtype, maps it
read-only and refuses NaN or infinite states and actions
(:func:`~aed_rl.data.memmap.open_memmap`).

One row per step ``t`` of every kept episode, episodes back to back:

===================  ==============================  =========================================
key                  dtype / shape                   meaning
===================  ==============================  =========================================
``IMAGE_KEY``        ``uint8 (3, S, n_cam*S)``       frame observed at ``t``
``STATE_KEY``        ``float32 (d_s,)``              proprio at ``t``
``ACTION_KEY``       ``float32 (d_f,)``              raw action taken at ``t``
``EPISODE_ID_KEY``   ``int64 ()``                    episode index (manifest ``episodes``)
``TASK_ID_KEY``      ``int64 ()``                    index into the manifest's ``tasks``
``STEP_KEY``         ``int64 ()``                    ``t`` within the episode
``SUCCESS_KEY``      ``bool ()``                     task solved in the observation at ``t``
===================  ==============================  =========================================

A dataset of a learner's rollouts labelled by the scripted expert (``manifest.label_horizon = H > 0``)
also holds, per step: ``EXPERT_CHUNK_KEY`` ``float32 (H, d_f)`` (the expert's next ``H`` actions from that
state, zeros where not valid), ``EXPERT_CHUNK_VALID_KEY`` ``bool (H,)`` (all False on an unlabelled step)
and ``EXPERT_ACTED_KEY`` ``bool ()`` (the executed ``ACTION_KEY`` came from the expert). ``ACTION_KEY`` is
always what was executed: the history the policy saw. A dataset with ``manifest.rewards`` holds the
outcome of the action taken at ``t`` too: ``REWARD_KEY`` ``float32 ()``, the env's reward, and
``NEXT_SUCCESS_KEY`` ``bool ()``, whether it solved the task (a rollout that stops at its first success
stores no solved observation, so ``SUCCESS_KEY`` alone cannot tell a solved episode from a cut one).

No pickle anywhere: tensordict's memmap format is JSON metadata + raw arrays.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorStorage

from aed_rl.data.manifest import MANIFEST_NAME, DatasetManifest
from aed_rl.data.memmap import content_hashes, first_nonfinite_row, open_memmap
from aed_rl.data.normalization import DEFAULT_SCALE_FLOOR, MinMaxNormalizer
from aed_rl.files import disk_full_as_error
from aed_rl.keys import (
    ACTION_KEY,
    EPISODE_ID_KEY,
    EXPERT_ACTED_KEY,
    EXPERT_CHUNK_KEY,
    EXPERT_CHUNK_VALID_KEY,
    IMAGE_KEY,
    NEXT_SUCCESS_KEY,
    REWARD_KEY,
    STATE_KEY,
    STEP_KEY,
    SUCCESS_KEY,
    TASK_ID_KEY,
)

__all__ = ["DatasetWriter", "DemonstrationDataset", "step_schema"]

#: The per-step keys :meth:`DatasetWriter.add_episode` fills in; an episode brings every other key of the schema.
FILLED_KEYS = (EPISODE_ID_KEY, TASK_ID_KEY, STEP_KEY)


def step_schema(manifest: DatasetManifest) -> dict:
    """Per-step key -> ``(dtype, shape)`` of a dataset with this manifest."""
    scalar = ()
    schema = {
        IMAGE_KEY: (torch.uint8, manifest.image_shape),
        STATE_KEY: (torch.float32, (manifest.state_dim,)),
        ACTION_KEY: (torch.float32, (manifest.action_dim,)),
        EPISODE_ID_KEY: (torch.int64, scalar),
        TASK_ID_KEY: (torch.int64, scalar),
        STEP_KEY: (torch.int64, scalar),
        SUCCESS_KEY: (torch.bool, scalar),
    }
    if manifest.label_horizon:
        schema.update({
            EXPERT_CHUNK_KEY: (torch.float32, (manifest.label_horizon, manifest.action_dim)),
            EXPERT_CHUNK_VALID_KEY: (torch.bool, (manifest.label_horizon,)),
            EXPERT_ACTED_KEY: (torch.bool, scalar),
        })
    if manifest.rewards:
        schema.update({REWARD_KEY: (torch.float32, scalar), NEXT_SUCCESS_KEY: (torch.bool, scalar)})
    return schema


class DatasetWriter:
    """Appends episodes to a new dataset directory; :meth:`close` makes it loadable.

    Rows go into a ``LazyMemmapStorage`` of ``capacity`` rows (its files are
    sparse: unused capacity costs no disk). The manifest, with the min–max
    action statistics of everything written and the SHA-256 of each step
    file, is written by :meth:`close` only, so an interrupted collection
    leaves a directory that is refused.

    Args:
        path: the dataset directory (must not hold a dataset yet).

    Keyword Args:
        tasks, instructions, cameras, image_size, action_dim, state_dim,
        arm_mask: see :class:`~aed_rl.data.manifest.DatasetManifest`.
        capacity: the most rows the dataset may get.
        scale_floor: floor on ``max - min`` of the action scaling.
        label_horizon: ``H`` of the expert chunk labels every episode brings; 0: none.
        rewards: every episode brings ``REWARD_KEY`` and ``NEXT_SUCCESS_KEY`` ``[T]``, each step's action's
            reward and whether it solved the task.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> root = tempfile.mkdtemp()
        >>> writer = DatasetWriter(root + "/ds", tasks=["reach-v3"], instructions=["Reach."],
        ...     cameras=["a", "b"], image_size=4, action_dim=2, state_dim=3, arm_mask=[True, False],
        ...     capacity=100)
        >>> T = 5
        >>> episode = TensorDict({("observation", "image"): torch.zeros(T, 3, 4, 8, dtype=torch.uint8),
        ...     ("observation", "state"): torch.zeros(T, 3), "action": torch.rand(T, 2),
        ...     "success": torch.zeros(T, dtype=torch.bool)}, [T])
        >>> writer.add_episode(episode, task_id=0)
        >>> writer.close().num_steps
        5
        >>> len(DemonstrationDataset(root + "/ds"))
        5
    """

    def __init__(
        self,
        path: str | Path,
        *,
        tasks: Sequence[str],
        instructions: Sequence[str],
        cameras: Sequence[str],
        image_size: int,
        action_dim: int,
        state_dim: int,
        arm_mask: Sequence[bool],
        capacity: int,
        scale_floor: float = DEFAULT_SCALE_FLOOR,
        label_horizon: int = 0,
        rewards: bool = False,
    ) -> None:
        self.path = Path(path)
        if (self.path / MANIFEST_NAME).exists():
            raise ValueError(f"DatasetWriter: {self.path} already holds a dataset; choose a new directory")
        if (self.path / "steps").exists():
            raise ValueError(f"DatasetWriter: {self.path} holds an interrupted collection (steps/ without "
                             f"{MANIFEST_NAME}); delete it to collect there again, or choose a new directory")
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"DatasetWriter: capacity must be a positive int, got {capacity!r}")
        self.manifest = DatasetManifest(
            tasks=list(tasks), instructions=list(instructions), cameras=list(cameras), image_size=image_size,
            action_dim=action_dim, state_dim=state_dim, arm_mask=[bool(m) for m in arm_mask],
            action_min=[0.0] * action_dim, action_max=[0.0] * action_dim, action_scale_floor=scale_floor,
            episodes=[], num_steps=0, label_horizon=label_horizon,
            rewards=rewards,
        )
        self.manifest.validate("DatasetWriter")
        self.path.mkdir(parents=True, exist_ok=True)
        self._schema = step_schema(self.manifest)
        self._storage = LazyMemmapStorage(capacity, scratch_dir=self.path / self.manifest.storage)
        self._action_min = torch.full((action_dim,), float("inf"))
        self._action_max = torch.full((action_dim,), float("-inf"))
        self.capacity = capacity

    def add_episode(self, episode: TensorDictBase, task_id: int) -> None:
        """Appends one episode.

        Args:
            episode: a ``[T]`` TensorDict with ``IMAGE_KEY``, ``STATE_KEY``,
                ``ACTION_KEY`` and ``SUCCESS_KEY`` (and the expert's labels when ``label_horizon``,
                ``REWARD_KEY`` and ``NEXT_SUCCESS_KEY`` with ``rewards``;
                shapes and dtypes as in the module docstring; the ids are filled in here).
            task_id: index into ``tasks``.

        Raises:
            ValueError: a key is missing or of another shape, the rows exceed the capacity, or a state or
                action is NaN or infinite (naming the key and row).
        """
        if episode.batch_dims != 1 or episode.shape[0] < 1:
            raise ValueError(f"DatasetWriter.add_episode: expected a [T] TensorDict with T >= 1, got {episode.shape}")
        if not 0 <= task_id < len(self.manifest.tasks):
            raise ValueError(f"DatasetWriter.add_episode: task_id={task_id} not in [0, {len(self.manifest.tasks)})")
        T, n = episode.shape[0], self.manifest.num_steps
        if n + T > self.capacity:
            raise ValueError(f"DatasetWriter.add_episode: {n} + {T} rows exceed capacity={self.capacity}")
        rows = TensorDict(batch_size=[T])
        for key in (key for key in self._schema if key not in FILLED_KEYS):
            dtype, shape = self._schema[key]
            value = episode.get(key, None)
            if value is None or tuple(value.shape[1:]) != tuple(shape):
                found = None if value is None else tuple(value.shape)
                raise ValueError(
                    f"DatasetWriter.add_episode: {key!r} must be ({T}, *{tuple(shape)}) {dtype}, got {found}"
                )
            rows.set(key, value.to(dtype))
            if dtype.is_floating_point and (row := first_nonfinite_row(rows.get(key))) is not None:
                raise ValueError(f"DatasetWriter.add_episode: {key!r} holds NaN or infinity in row {row}")
        episode_id = len(self.manifest.episodes)
        rows.set(EPISODE_ID_KEY, torch.full((T,), episode_id, dtype=torch.int64))
        rows.set(TASK_ID_KEY, torch.full((T,), task_id, dtype=torch.int64))
        rows.set(STEP_KEY, torch.arange(T))
        if self._storage.initialized:
            self._reserve(n, T)
        with disk_full_as_error(self.path / self.manifest.storage):  # the first episode creates the files
            self._storage.set(torch.arange(n, n + T), rows)
        actions = rows.get(ACTION_KEY)
        self._action_min = torch.minimum(self._action_min, actions.amin(0))
        self._action_max = torch.maximum(self._action_max, actions.amax(0))
        self.manifest.episodes.append({"task_id": task_id, "start": n, "length": T})
        self.manifest.num_steps = n + T

    def _reserve(self, start: int, rows: int) -> None:
        """Allocate disk blocks for ``rows`` rows from ``start`` in every step file before they are written.

        The files are sparse: a write through the memory map into a block the full disk cannot give is a
        SIGBUS that kills the process without a word. Allocated first, the same shortage is a :class:`DiskFull`
        naming the file. (The first episode creates the files; collection checks the free space up front.)
        """
        for _, tensor in self._storage._storage.items(include_nested=True, leaves_only=True):
            row_bytes = tensor[0].numel() * tensor.element_size()
            with disk_full_as_error(tensor.filename), open(tensor.filename, "r+b") as f:
                os.posix_fallocate(f.fileno(), start * row_bytes, rows * row_bytes)

    def close(self, expert_success: dict[str, dict[str, int]] | None = None) -> DatasetManifest:
        """Writes the manifest (atomically, last), with each step file's hash: the dataset becomes loadable."""
        if not self.manifest.episodes:
            raise ValueError(f"DatasetWriter.close: no episodes were added to {self.path}; nothing to save")
        self.manifest.action_min = self._action_min.tolist()
        self.manifest.action_max = self._action_max.tolist()
        self.manifest.expert_success = dict(expert_success or {})
        self.manifest.step_hashes = content_hashes(self.path / self.manifest.storage, self.manifest.num_steps)
        self.manifest.write(self.path)
        return self.manifest


class DemonstrationDataset:
    """A demonstration dataset loaded from disk (memmapped: nothing is read up front).

    Args:
        path: a directory written by :class:`DatasetWriter`.

    Raises:
        ValueError: naming the file and what was expected, when the manifest
            is missing (interrupted collection), foreign or of the wrong field
            types, or a step file is truncated, does not match the manifest or
            holds NaN or infinity (naming the row).

    Attributes:
        manifest: the :class:`~aed_rl.data.manifest.DatasetManifest`.
        steps: the step TensorDict ``[N]`` (see the module table), mapped read-only from disk.
        normalizer: the :class:`MinMaxNormalizer` of the actions.

    Examples:
        >>> import tempfile
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> from aed_rl.data.synthetic import write_synthetic_dataset
        >>> root = tempfile.mkdtemp() + "/ds"
        >>> _ = write_synthetic_dataset(root)
        >>> ds = DemonstrationDataset(root)
        >>> ds.episode(1)["step"].tolist()
        [0, 1, 2, 3, 4, 5, 6]
        >>> rb = TensorDictReplayBuffer(storage=ds.storage(), batch_size=8)
        >>> rb.sample()["observation", "image"].shape
        torch.Size([8, 3, 16, 32])
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.manifest = DatasetManifest.read(self.path)
        storage_dir = self.path / self.manifest.storage
        steps = open_memmap(storage_dir, rows=self.manifest.num_steps)
        if steps.batch_dims != 1:
            raise ValueError(f"{storage_dir}: holds a batch of {list(steps.shape)}, expected one dimension of rows")
        for key, (dtype, shape) in step_schema(self.manifest).items():
            value = steps.get(key, None)
            if value is None or value.dtype != dtype or tuple(value.shape[1:]) != tuple(shape):
                found = None if value is None else (value.dtype, tuple(value.shape[1:]))
                raise ValueError(f"{storage_dir}: {key!r} is {found}, manifest expects {(dtype, tuple(shape))}")
        self.steps = steps
        lengths = torch.tensor([ep["length"] for ep in self.manifest.episodes])
        expected = torch.repeat_interleave(torch.arange(len(lengths)), lengths)
        if not torch.equal(self.steps.get(EPISODE_ID_KEY), expected):
            raise ValueError(f"{storage_dir}: episode ids do not match the manifest's episode index")
        self.normalizer = MinMaxNormalizer(
            self.manifest.action_min, self.manifest.action_max, scale_floor=self.manifest.action_scale_floor
        )

    def __len__(self) -> int:
        return self.manifest.num_steps

    @property
    def num_episodes(self) -> int:
        return len(self.manifest.episodes)

    def solved_episodes(self) -> torch.Tensor:
        """``bool [E]``: whether each episode reached a success (an action that solved the task, where the
        dataset keeps the actions' outcomes; else a solved observation)."""
        flags = self.steps.get(NEXT_SUCCESS_KEY if self.manifest.rewards else SUCCESS_KEY)
        episodes = self.steps.get(EPISODE_ID_KEY)
        return torch.zeros(self.num_episodes, dtype=torch.bool).index_put_((episodes,), flags.clone(), accumulate=True)

    def episode(self, index: int) -> TensorDictBase:
        """The rows ``[T]`` of episode ``index``."""
        if not 0 <= index < self.num_episodes:
            raise ValueError(f"DemonstrationDataset.episode: index {index} not in [0, {self.num_episodes})")
        ep = self.manifest.episodes[index]
        return self.steps[ep["start"]:ep["start"] + ep["length"]]

    def content_hashes(self, memo: str | os.PathLike | None = None) -> dict[str, str]:
        """SHA-256 of each step file's ``num_steps`` rows, checked against the manifest's ``step_hashes``.

        A dataset written before aed_rl recorded them (``step_hashes`` empty) is hashed, not checked.

        Args:
            memo: a sidecar remembering the hashes of unchanged files (see
                :func:`~aed_rl.data.memmap.content_hashes`).

        Returns:
            step file path under ``storage`` -> hex digest.

        Raises:
            ValueError: naming the step file whose content is not what the collection recorded.
        """
        storage_dir = self.path / self.manifest.storage
        hashes = content_hashes(storage_dir, self.manifest.num_steps, memo)
        recorded = self.manifest.step_hashes
        if recorded and recorded != hashes:
            name = min(n for n in set(hashes) | set(recorded) if hashes.get(n) != recorded.get(n))
            raise ValueError(f"{storage_dir / name}: content differs from the SHA-256 that {self.path / MANIFEST_NAME} "
                             "recorded at collection; the step data changed after collection (restore it, or "
                             "collect again)")
        return hashes

    def storage(self, keys: Sequence | None = None) -> TensorStorage:
        """A TorchRL storage over the steps (no copy), for ``TensorDictReplayBuffer``.

        ``keys``: only these entries (e.g. ``[EPISODE_ID_KEY, STEP_KEY]``, all a
        :class:`~aed_rl.data.WindowTransform` reads, so sampling skips the frames).
        """
        return TensorStorage(self.steps if keys is None else self.steps.select(*keys))
