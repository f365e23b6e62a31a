"""Success-rate statistics and result tables for evaluations and experiments.

Success rates over a few dozen episodes are noisy, so every rate is reported
with a Wilson score interval (95 % by default), which stays inside [0, 1] and
is sensible at 0 % and 100 %, unlike the normal approximation.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from aed_rl.files import write_text_atomic

__all__ = ["wilson_interval", "TaskResult", "summarize", "write_results"]


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Examples:
        >>> [round(v, 4) for v in wilson_interval(8, 10)]
        [0.4902, 0.9433]
        >>> wilson_interval(0, 0)
        (0.0, 1.0)
    """
    if trials < 0 or not 0 <= successes <= max(trials, 0):
        raise ValueError(f"need 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class TaskResult:
    """Outcome of the evaluation episodes of one task."""

    task: str
    successes: int
    episodes: int
    lengths: list[int] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)  # reasons of episodes that raised

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)


def summarize(results: Sequence[TaskResult]) -> dict:
    """Per-task and mean success with 95 % intervals, as a JSON-ready dict.

    The mean is over tasks (each task weighs the same, as in the paper's
    tables); its interval pools all episodes.
    """
    successes = sum(r.successes for r in results)
    episodes = sum(r.episodes for r in results)
    tasks = {
        r.task: {
            "success_rate": r.rate, "ci95": list(r.interval), "successes": r.successes,
            "episodes": r.episodes,
            "mean_length": sum(r.lengths) / len(r.lengths) if r.lengths else None,
            "failures": r.failures,
        }
        for r in results
    }
    mean = sum(r.rate for r in results) / len(results) if results else 0.0
    return {"tasks": tasks, "mean_success_rate": mean, "pooled_ci95": list(wilson_interval(successes, episodes)),
            "episodes": episodes}


def _markdown(summary: Mapping) -> str:
    lines = ["| task | success | 95 % CI | episodes | mean length | errors |", "|---|---|---|---|---|---|"]
    for task, row in summary["tasks"].items():
        low, high = row["ci95"]
        length = f"{row['mean_length']:.0f}" if row["mean_length"] is not None else "-"
        lines.append(f"| {task} | {100 * row['success_rate']:.0f} % | {100 * low:.0f}–{100 * high:.0f} % | "
                     f"{row['episodes']} | {length} | {len(row['failures'])} |")
    low, high = summary["pooled_ci95"]
    lines.append(f"| **mean** | **{100 * summary['mean_success_rate']:.1f} %** | {100 * low:.0f}–{100 * high:.0f} % "
                 f"(pooled) | {summary['episodes']} | | |")
    return "\n".join(lines) + "\n"


def write_results(summary: Mapping, directory: str | os.PathLike, name: str = "results") -> tuple[Path, Path]:
    """Write ``{name}.json`` and ``{name}.md`` atomically; returns both paths.

    Examples:
        >>> import tempfile
        >>> s = summarize([TaskResult("reach", 9, 10, [50] * 10), TaskResult("push", 5, 10, [90] * 10)])
        >>> json_path, md_path = write_results(s, tempfile.mkdtemp())
        >>> print(md_path.read_text().splitlines()[-1])
        | **mean** | **70.0 %** | 48–85 % (pooled) | 20 | | |
    """
    directory = Path(directory)
    return (write_text_atomic(directory / f"{name}.json", json.dumps(summary, indent=2)),
            write_text_atomic(directory / f"{name}.md", _markdown(summary)))

