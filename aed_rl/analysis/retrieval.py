"""How often each dictionary entry is retrieved, per task (paper App. F.2, Eq. 11).

Every window retrieves, for each of its ``V`` history intervals, the rows
``D(zeta_j[l])`` of its valid FAST ids (the ids the model's dictionary looks
up: ``mask`` True and not PAD). The paper pairs consecutive intervals into
``G = V / 2`` statistical groups (for ``V = 8``: four eight-action groups,
without re-tokenizing) and reports, for a window of task ``t``,

    Frequency(t, k) = (1 / G) sum_g 1{k in G_{t,g}} x 100 %,

the share of groups in which entry ``k`` occurs at all (repetitions inside a
group count once). :func:`group_coverage` is that equation per window;
:func:`retrieval_frequency` averages it over all windows of each task and
also counts plain retrievals.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from aed_rl.analysis.plotting import annotated_heatmap, save_figure, subplots

__all__ = ["group_coverage", "RetrievalFrequency", "retrieval_frequency", "plot_retrieval_heatmap"]


def _valid_ids(ids: torch.Tensor, mask: torch.Tensor, num_entries: int) -> torch.Tensor:
    """``ids`` with every non-retrieved position set to ``num_entries`` (the PAD id)."""
    if ids.ndim != 3 or ids.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"token ids: expected long [W, V, M], got {ids.dtype} {list(ids.shape)}")
    if mask.shape != ids.shape or mask.dtype != torch.bool:
        raise ValueError(f"token mask: expected bool {list(ids.shape)} like the ids, got "
                         f"{mask.dtype} {list(mask.shape)}")
    valid = mask & (ids != num_entries)
    if valid.any() and (int(ids[valid].min()) < 0 or int(ids[valid].max()) >= num_entries):
        raise ValueError(f"token ids: valid ids must lie in [0, {num_entries}) (PAD is {num_entries}); got "
                         f"{int(ids[valid].min())}..{int(ids[valid].max())}")
    return ids.long().masked_fill(~valid, num_entries)


def group_coverage(ids: torch.Tensor, mask: torch.Tensor, num_entries: int, group_size: int = 2) -> torch.Tensor:
    """Eq. 11 for each window: the share of interval groups that retrieve each entry.

    Args:
        ids: ``long [W, V, M]`` FAST ids of each window's history intervals.
        mask: ``bool [W, V, M]``, True on real ids.
        num_entries: dictionary entries ``N`` (id ``N`` is PAD).
        group_size: consecutive intervals per statistical group (the paper: 2).

    Returns:
        ``float [W, N]`` in ``[0, 1]``, multiples of ``1 / G`` with ``G = V / group_size``.

    Examples:
        >>> import torch
        >>> ids = torch.tensor([[[0, 1], [1, 5], [2, 2], [3, 5]]])  # one window, V=4, M=2, PAD=5
        >>> group_coverage(ids, ids != 5, num_entries=5)  # groups {0, 1} and {2, 3}
        tensor([[0.5000, 0.5000, 0.5000, 0.5000, 0.0000]])
    """
    ids = _valid_ids(ids, mask, num_entries)
    windows, intervals, tokens = ids.shape
    if group_size < 1 or intervals % group_size:
        raise ValueError(f"group_coverage: V={intervals} intervals do not split into groups of {group_size}")
    groups = ids.reshape(windows, intervals // group_size, group_size * tokens)
    present = torch.zeros(windows, groups.shape[1], num_entries + 1, dtype=torch.bool)
    present.scatter_(2, groups, True)
    return present[..., :num_entries].float().mean(1)


@dataclass
class RetrievalFrequency:
    """Per-task retrieval statistics of the ``N`` dictionary entries (``T`` tasks).

    Attributes:
        tasks: the task names.
        windows: ``long [T]`` windows counted per task.
        counts: ``long [T, N]`` retrievals of each entry over all intervals of the task's windows.
        coverage: ``float [T, N]`` group coverage (Eq. 11) averaged over the task's windows.
    """

    tasks: list[str]
    windows: torch.Tensor
    counts: torch.Tensor
    coverage: torch.Tensor

    @property
    def share(self) -> torch.Tensor:
        """``float [T, N]``: each entry's fraction of its task's retrievals."""
        return self.counts / self.counts.sum(-1, keepdim=True).clamp_min(1)

    def shared_ids(self, top: int = 20) -> torch.Tensor:
        """The ``top`` entries retrieved by the most tasks (ties: higher mean coverage first), ``long [<= top]``."""
        tasks_using = (self.counts > 0).sum(0)
        order = sorted(range(self.counts.shape[1]),
                       key=lambda k: (-int(tasks_using[k]), -float(self.coverage[:, k].mean()), k))
        return torch.tensor([k for k in order if tasks_using[k] > 0][:top], dtype=torch.long)

    def summary(self, top: int = 20) -> dict:
        """JSON-ready: per task, its windows and top entries; the most shared entries with coverage and share."""
        used, share = (self.counts > 0).sum(0), self.share
        per_task = {}
        for t, task in enumerate(self.tasks):
            ranked = self.coverage[t].argsort(descending=True)[: min(top, int((self.counts[t] > 0).sum()))]
            per_task[task] = {"windows": int(self.windows[t]), "retrievals": int(self.counts[t].sum()),
                              "distinct_ids": int((self.counts[t] > 0).sum()),
                              "top_ids": {str(int(k)): round(100 * float(self.coverage[t, k]), 2) for k in ranked}}
        shared = self.shared_ids(top)
        return {
            "statistic": "mean over each task's windows of Eq. 11 (percent of interval groups "
                         "retrieving the id)",
            "tasks": per_task,
            "ids_used_by_every_task": int((used == len(self.tasks)).sum()),
            "ids_used": int((used > 0).sum()),
            "most_shared": [{"id": int(k), "tasks": int(used[k]),
                             "coverage_percent": {task: round(100 * float(self.coverage[t, k]), 2)
                                                  for t, task in enumerate(self.tasks)},
                             "share_percent": {task: round(100 * float(share[t, k]), 2)
                                               for t, task in enumerate(self.tasks)}} for k in shared],
        }


def retrieval_frequency(ids: torch.Tensor, mask: torch.Tensor, task_ids: torch.Tensor, tasks: Sequence[str],
                        num_entries: int, *, group_size: int = 2, chunk: int = 4096) -> RetrievalFrequency:
    """Retrieval counts and mean group coverage of every entry, per task.

    Args:
        ids, mask: ``[W, V, M]`` ids and mask of ``W`` windows (see :func:`group_coverage`).
        task_ids: ``long [W]`` each window's task, indexing ``tasks``.
        tasks: the task names.
        num_entries: ``N``.

    Keyword Args:
        group_size: intervals per group (paper: 2). chunk: windows processed at a time (bounds memory).

    Examples:
        >>> import torch
        >>> ids = torch.tensor([[[0, 3], [0, 3]], [[1, 3], [2, 3]], [[2, 2], [2, 3]]])  # W=3, V=2, M=2, PAD=3
        >>> result = retrieval_frequency(ids, ids != 3, torch.tensor([0, 0, 1]), ["a", "b"], 3, group_size=1)
        >>> result.counts.tolist(), result.coverage.tolist()
        ([[2, 1, 1], [0, 0, 3]], [[0.5, 0.25, 0.25], [0.0, 0.0, 1.0]])
    """
    task_ids = torch.as_tensor(task_ids).long()
    if task_ids.shape != ids.shape[:1] or (task_ids.numel() and not 0 <= int(task_ids.min()) <= int(task_ids.max())
                                           < len(tasks)):
        raise ValueError(f"task_ids: expected long [{ids.shape[0]}] in [0, {len(tasks)}), got {list(task_ids.shape)}")
    num_tasks = len(tasks)
    counts = torch.zeros(num_tasks, num_entries + 1, dtype=torch.long)
    coverage = torch.zeros(num_tasks, num_entries, dtype=torch.float64)
    for i in range(0, ids.shape[0], chunk):
        rows, task = slice(i, i + chunk), task_ids[i:i + chunk]
        flat = _valid_ids(ids[rows], mask[rows], num_entries).flatten(1)
        counts.index_put_((task[:, None].expand_as(flat), flat), torch.ones_like(flat), accumulate=True)
        coverage.index_add_(0, task, group_coverage(ids[rows], mask[rows], num_entries, group_size).double())
    windows = torch.bincount(task_ids, minlength=num_tasks)
    coverage /= windows.clamp_min(1)[:, None]
    return RetrievalFrequency(list(tasks), windows, counts[:, :num_entries], coverage.float())


def plot_retrieval_heatmap(result: RetrievalFrequency, path: str | os.PathLike, top: int = 20) -> Path:
    """Heat map ``tasks x most shared ids`` of the mean group coverage (percent), as a PNG."""
    shared = result.shared_ids(top)
    values = 100 * result.coverage[:, shared].numpy()
    fig, ax = subplots(figsize=(max(4.0, 0.45 * len(shared) + 2.5), max(2.5, 0.4 * len(result.tasks) + 1.5)))
    image = annotated_heatmap(ax, values, result.tasks, shared.tolist(), vmin=0, vmax=100)
    ax.set_xlabel("dictionary id (most shared first)")
    ax.set_title("AED retrieval frequency: % of interval groups retrieving the id (App. F.2)", fontsize=9)
    fig.colorbar(image, ax=ax, label="%")
    return save_figure(fig, path)
