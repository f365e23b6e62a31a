"""A small synthetic dataset in the real on-disk format, for examples, tests and benchmarks.

Values are chosen so that a window can be checked by eye: the frame of row
``i`` is filled with ``i % 251`` (channel 0) and its step (channel 1), and
actions are random in [-1, 1] except the last (gripper) dimension, which is
constant per task.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict

from aed_rl.data.dataset import DatasetWriter, DemonstrationDataset
from aed_rl.keys import ACTION_KEY, IMAGE_KEY, NEXT_SUCCESS_KEY, REWARD_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["write_synthetic_dataset"]


def write_synthetic_dataset(
    path: str | Path,
    *,
    lengths: Sequence[int] = (12, 7, 20, 3),
    num_tasks: int = 2,
    image_size: int = 16,
    action_dim: int = 4,
    state_dim: int = 7,
    seed: int = 0,
    rewards: bool = False,
) -> DemonstrationDataset:
    """Writes episodes of the given ``lengths`` (task ``e % num_tasks``) and loads them back; ``rewards``: each
    step also earns ``t / 10`` (``REWARD_KEY``) and keeps its action's outcome (``NEXT_SUCCESS_KEY``).

    Examples:
        >>> import tempfile
        >>> ds = write_synthetic_dataset(tempfile.mkdtemp() + "/ds")
        >>> len(ds), ds.num_episodes, ds.manifest.image_shape
        (42, 4, (3, 16, 32))
    """
    tasks = [f"task-{i}" for i in range(num_tasks)]
    writer = DatasetWriter(
        path, tasks=tasks, instructions=[f"Do task {i}." for i in range(num_tasks)], cameras=["left", "right"],
        image_size=image_size, action_dim=action_dim, state_dim=state_dim,
        arm_mask=[True] * (action_dim - 1) + [False], capacity=max(sum(lengths), 1), rewards=rewards,
    )
    g = torch.Generator().manual_seed(seed)
    row = 0
    for e, T in enumerate(lengths):
        frames = torch.zeros(T, 3, image_size, 2 * image_size, dtype=torch.uint8)
        frames[:, 0] = ((row + torch.arange(T)) % 251).to(torch.uint8).view(T, 1, 1)
        frames[:, 1] = torch.arange(T, dtype=torch.uint8).view(T, 1, 1)
        actions = torch.rand(T, action_dim, generator=g) * 2 - 1
        actions[:, -1] = e % num_tasks  # a constant dimension within a task
        episode = TensorDict(
            {
                IMAGE_KEY: frames,
                STATE_KEY: torch.randn(T, state_dim, generator=g),
                ACTION_KEY: actions,
                SUCCESS_KEY: torch.arange(T) >= T - 2,
            },
            batch_size=[T],
        )
        if rewards:  # the action before the first solved observation solves the task
            episode.update({REWARD_KEY: torch.arange(T, dtype=torch.float32) / 10, NEXT_SUCCESS_KEY: torch.arange(T) >= T - 3})
        writer.add_episode(episode, task_id=e % num_tasks)
        row += T
    writer.close()
    return DemonstrationDataset(path)
