"""Cross-task cosine similarity of action embeddings, same skill vs different skills (paper App. F.1).

The paper's statistical unit is one four-action interval and its *action
content embedding*: the interval's FAST ids looked up in the AED, mean-pooled
over the valid ids and projected (Eq. 3 before the position ``p_j`` and
before visual cross-attention). This module reads it, and the visually
conditioned ``e_v`` of Eq. 6 as well, from the model itself
(:meth:`~aed_rl.modules.AEDWorldActionModel.prefix_stages`), and compares
them on two units:

- ``interval``: one embedding per history interval ``[V, d_a]`` row, labelled
  with its steps' majority skill (the paper's unit);
- ``window``: the embeddings of a window mean-pooled over its ``V`` intervals,
  labelled with the majority skill of its whole history.

Only *cross-task* pairs of samples count. For skills ``a, b`` the matrix entry
is the mean cosine similarity over all pairs of samples of different tasks
labelled ``a`` and ``b``; the diagonal is "same skill". Per skill ``s`` and
task pair ``{t1, t2}`` (the paper's violin samples), the same-skill score is
the mean cosine over pairs labelled ``s`` in both, the different-skill score
the mean over pairs with ``s`` on one side and another skill on the other
(each a pair-count-weighted average); the reported gap is the difference of
their medians over task pairs. Everything is computed from per-(task, skill)
sums of unit vectors, so no ``n x n`` matrix is formed.
"""
from __future__ import annotations

import itertools
import math
import os
import statistics
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from aed_rl.analysis.plotting import annotated_heatmap, save_figure, subplots
from aed_rl.analysis.skills import SKILLS, SkillThresholds, history_skill_labels, label_dataset
from aed_rl.modules import AEDWorldActionModel

if TYPE_CHECKING:  # the trainers stand above the analyses' pure parts
    from aed_rl.analysis.checkpoint_windows import CheckpointWindows

__all__ = ["SkillSimilarity", "skill_similarity", "prefix_embeddings", "cross_task_similarity",
           "plot_skill_similarity"]

#: ``prefix_stages`` entries compared: the paper's action content and the visually conditioned prefix.
SOURCES = {"content": "action content (App. F.1: pooled, projected, before p_j and VC)",
           "e_v": "visually conditioned e_v (Eq. 6)"}


@dataclass
class SkillSimilarity:
    """Cross-task cosine similarities between the skills present (``S`` of them).

    Attributes:
        skills: the skill names of the rows/columns.
        matrix: ``float [S, S]`` mean cross-task cosine similarity of samples labelled ``a`` and ``b``.
        pairs: ``long [S, S]`` cross-task sample pairs behind each entry.
        same, different: mean over all cross-task pairs of the same / of different skills.
        per_skill: skill -> ``same_median``, ``different_median``, ``gap``, ``task_pairs`` (the violin statistics).
        samples: labelled samples used.
    """

    skills: list[str]
    matrix: torch.Tensor
    pairs: torch.Tensor
    same: float
    different: float
    per_skill: dict[str, dict]
    samples: int

    def summary(self) -> dict:
        """JSON-ready."""
        return {"samples": self.samples, "same_skill_mean": self.same, "different_skill_mean": self.different,
                "gap": self.same - self.different, "skills": self.skills,
                "matrix": [[round(float(v), 4) for v in row] for row in self.matrix],
                "pairs": self.pairs.tolist(), "per_skill": self.per_skill}


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def skill_similarity(embeddings: torch.Tensor, skills: torch.Tensor, tasks: torch.Tensor) -> SkillSimilarity:
    """Cross-task similarity of ``embeddings`` grouped by skill (see the module docstring).

    Args:
        embeddings: ``float [n, d]``. skills: ``long [n]`` indices into :data:`~aed_rl.analysis.skills.SKILLS`
            (-1: unlabelled, left out). tasks: ``long [n]`` task of each sample.

    Examples:
        >>> import torch
        >>> x = torch.tensor([[1.0, 0], [0, 1], [1, 0], [0.6, 0.8]])   # tasks 0, 0, 1, 1
        >>> result = skill_similarity(x, torch.tensor([0, 4, 0, 4]), torch.tensor([0, 0, 1, 1]))
        >>> result.skills, [[round(v, 3) for v in row] for row in result.matrix.tolist()]
        (['reach', 'push'], [[1.0, 0.3], [0.3, 0.8]])
        >>> round(result.same, 3), round(result.different, 3)
        (0.9, 0.3)
    """
    if embeddings.ndim != 2 or skills.shape != embeddings.shape[:1] or tasks.shape != embeddings.shape[:1]:
        raise ValueError(f"skill_similarity: expected embeddings [n, d] with skills and tasks [n], got "
                         f"{list(embeddings.shape)}, {list(skills.shape)}, {list(tasks.shape)}")
    keep = skills >= 0
    x, skills, tasks = F.normalize(embeddings[keep].double(), dim=-1), skills[keep], tasks[keep]
    present, s_index = skills.unique(return_inverse=True)
    task_list, t_index = tasks.unique(return_inverse=True)
    present = present.tolist()
    # group sums of unit vectors: sums[t, s] = sum over samples of task t and skill s
    sums = torch.zeros(len(task_list), len(present), x.shape[1], dtype=torch.float64)
    counts = torch.zeros(len(task_list), len(present), dtype=torch.float64)
    sums.index_put_((t_index, s_index), x, accumulate=True)
    counts.index_put_((t_index, s_index), torch.ones(len(x), dtype=torch.float64), accumulate=True)
    # dot[t1, a, t2, b] = sum of cosines over pairs (task t1, skill a) x (task t2, skill b); keep t1 != t2
    dot = torch.einsum("iad,jbd->iajb", sums, sums)
    n_pairs = torch.einsum("ia,jb->iajb", counts, counts)
    cross = (1 - torch.eye(len(task_list), dtype=torch.float64))[:, None, :, None]
    dot_ab, pairs_ab = (dot * cross).sum((0, 2)), (n_pairs * cross).sum((0, 2))
    same_mask = torch.eye(len(present), dtype=torch.bool)
    per_skill = {}
    for a, skill in enumerate(present):
        same_scores, different_scores = [], []
        others = torch.arange(len(present)) != a
        for t1, t2 in itertools.combinations(range(len(task_list)), 2):
            if n_pairs[t1, a, t2, a] > 0:
                same_scores.append(float(dot[t1, a, t2, a] / n_pairs[t1, a, t2, a]))
            num = dot[t1, a, t2, others].sum() + dot[t2, a, t1, others].sum()
            den = n_pairs[t1, a, t2, others].sum() + n_pairs[t2, a, t1, others].sum()
            if den > 0:
                different_scores.append(float(num / den))
        same_median, different_median = _median(same_scores), _median(different_scores)
        per_skill[SKILLS[skill]] = {
            "same_median": same_median, "different_median": different_median, "task_pairs": len(same_scores),
            "gap": None if same_median is None or different_median is None else same_median - different_median,
        }

    def mean(selected: torch.Tensor) -> float:
        total = pairs_ab[selected].sum()
        return float(dot_ab[selected].sum() / total) if total > 0 else float("nan")

    return SkillSimilarity(skills=[SKILLS[s] for s in present], matrix=(dot_ab / pairs_ab).float(),
                           pairs=pairs_ab.long(), same=mean(same_mask), different=mean(~same_mask),
                           per_skill=per_skill, samples=len(x))


@torch.no_grad()
def prefix_embeddings(model: AEDWorldActionModel, batches: Iterable[TensorDictBase]) -> dict[str, torch.Tensor]:
    """``content`` and ``e_v`` (those the model has) of every window, each ``[n, V, d_a]``."""
    stacked: dict[str, list[torch.Tensor]] = {}
    for batch in batches:
        for name, value in model.prefix_stages(batch).items():
            if name in SOURCES:
                stacked.setdefault(name, []).append(value.float())
    return {name: torch.cat(stacked[name]) for name in SOURCES if name in stacked}


def cross_task_similarity(windows: CheckpointWindows, rows: torch.Tensor, *,
                          families: Mapping[str, str] | None = None, batch_size: int = 64,
                          thresholds: SkillThresholds = SkillThresholds()) -> dict[str, SkillSimilarity]:
    """:func:`skill_similarity` of each embedding source on each unit, over the windows at ``rows``.

    Returns:
        ``"{source}/{unit}"`` (sources ``content``, ``e_v``; units ``interval``, ``window``) -> result;
        empty when the model has no prefix (``prefix="none"``).

    Raises:
        ValueError: a task without a skill family (pass ``families``), or steps not shaped like Meta-World's.
    """
    mc = windows.config.model_config()
    step_labels = label_dataset(windows.dataset, families, thresholds)
    starts = torch.tensor([ep["start"] for ep in windows.dataset.manifest.episodes])
    lengths = torch.tensor([ep["length"] for ep in windows.dataset.manifest.episodes])
    episode_start = torch.repeat_interleave(starts, lengths)[rows]
    interval_labels, window_labels = history_skill_labels(step_labels, rows, episode_start, mc.history,
                                                          mc.intervals)
    tasks = windows.task_ids[rows]
    results = {}
    for name, values in prefix_embeddings(windows.model, windows.windows(rows, batch_size)).items():
        V = values.shape[1]
        results[f"{name}/interval"] = skill_similarity(values.flatten(0, 1), interval_labels.flatten(),
                                                       tasks.repeat_interleave(V))
        results[f"{name}/window"] = skill_similarity(values.mean(1), window_labels, tasks)
    return results


def plot_skill_similarity(results: Mapping[str, SkillSimilarity], path: str | os.PathLike) -> Path:
    """One skill x skill matrix of mean cross-task cosine similarity per result (diagonal: same skill)."""
    fig, axes = subplots(1, len(results), figsize=(3.6 * len(results) + 1, 3.8), squeeze=False, layout="constrained")
    for ax, (name, result) in zip(axes[0], results.items()):
        image = annotated_heatmap(ax, result.matrix.numpy(), result.skills, result.skills, fmt="{:.2f}",
                                  cmap="coolwarm", vmin=-1, vmax=1)
        ax.tick_params(axis="x", labelrotation=45)
        same, different = (f"{v:.3f}" if math.isfinite(v) else "n/a" for v in (result.same, result.different))
        ax.set_title(f"{name}\nsame {same} vs different {different}", fontsize=9)
    fig.colorbar(image, ax=list(axes[0]), label="cross-task cosine similarity")
    return save_figure(fig, path)
