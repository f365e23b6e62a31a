"""How far apart are two variants, counting the spread between training seeds? A hierarchical bootstrap.

The pooled Wilson interval and the paired McNemar test of :mod:`aed_rl.analysis.significance` measure how
well the evaluation episodes pin down *these checkpoints'* rates. A claim about a variant (a training
recipe) must also cover the seed-to-seed spread: another seed trains another checkpoint. The bootstrap
here resamples both levels. Each draw

1. resamples each variant's training runs (seeds) with replacement, the two variants independently (their
   runs are different models);
2. resamples the evaluation episodes with replacement within each task, the same draw for every run of
   both variants (every run evaluated the same episodes: they pair);
3. takes the difference of the two variants' means over their drawn runs of each run's success rate on the
   drawn episodes.

The interval is the 2.5th and 97.5th percentiles of that difference. With one run a side it is an episode
bootstrap of the paired difference; with several, a variant whose seeds disagree gets a wide interval
however many episodes each seed ran.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from aed_rl.analysis.significance import format_points

__all__ = ["SeedBootstrap", "seed_bootstrap"]


@dataclass(frozen=True)
class SeedBootstrap:
    """Variant a's mean success minus variant b's, with its hierarchical bootstrap interval.

    Attributes:
        difference: mean over a's runs of each run's success rate, minus the same of b (in [-1, 1]).
        ci95: ``(low, high)``, the 2.5th / 97.5th percentiles of the resampled differences.
        runs: ``(a's, b's)`` training runs resampled.
        episodes: the episodes each run evaluated.
        draws: bootstrap draws.
    """

    difference: float
    ci95: tuple[float, float]
    runs: tuple[int, int]
    episodes: int
    draws: int

    def line(self) -> str:
        """One line in points, e.g. ``+3.0 points, 95 % CI [-4.5, +10.0] (seeds and episodes resampled: 3 vs 3
        runs, 200 episodes each, 10000 draws)``."""
        low, high = self.ci95
        return (f"{format_points(self.difference)} points, 95 % CI [{format_points(low)}, {format_points(high)}] "
                f"(seeds and episodes resampled: {self.runs[0]} vs {self.runs[1]} runs, {self.episodes} episodes each, "
                f"{self.draws} draws)")


def _success_matrix(runs: Sequence[Sequence[Mapping]], side: str) -> tuple[list[tuple], np.ndarray]:
    """``(episode keys, successes [runs, episodes])`` of one side's runs, every run on the same episodes."""
    if not runs:
        raise ValueError(f"seed_bootstrap: variant {side} has no evaluated run")
    keys, rows = None, []
    for i, records in enumerate(runs):
        try:
            outcome = {(r["task"], r["episode"], r["seed"]): bool(r["success"]) for r in records}
        except KeyError as err:
            raise ValueError(f"seed_bootstrap: an episode record of run {i} of variant {side} lacks {err}") from None
        if not outcome:
            raise ValueError(f"seed_bootstrap: run {i} of variant {side} has no episode records")
        if len(outcome) != len(records):
            raise ValueError(f"seed_bootstrap: run {i} of variant {side} holds {len(records) - len(outcome)} "
                             "repeated episode(s) (the same task, index and seed)")
        if keys is None:
            keys = sorted(outcome)
        elif sorted(outcome) != keys:
            raise ValueError(f"seed_bootstrap: run {i} of variant {side} evaluated other episodes than run 0 "
                             "(tasks, episode indices or evaluation seeds): the runs do not pair")
        rows.append([outcome[k] for k in keys])
    return keys, np.asarray(rows, dtype=np.float64)


def seed_bootstrap(runs_a: Sequence[Sequence[Mapping]], runs_b: Sequence[Sequence[Mapping]], *, draws: int = 10_000,
                   seed: int = 0) -> SeedBootstrap:
    """The difference of two variants' mean success, resampled over training runs and episodes (module doc).

    Args:
        runs_a, runs_b: per training run of each variant, its episode records (``evaluate(...)["records"]``:
            ``task``, ``episode``, ``seed``, ``success``); every run of both on the same episodes.

    Keyword Args:
        draws: bootstrap draws.
        seed: the draws' generator seed (the same inputs and seed give the same interval).

    Raises:
        ValueError: a variant without runs or records, a record without its keys, or runs that evaluated
            other episodes.

    Examples:
        >>> solved = [{"task": "reach", "episode": e, "seed": e, "success": True} for e in range(4)]
        >>> failed = [dict(r, success=False) for r in solved]
        >>> b = seed_bootstrap([solved, failed], [failed], draws=1000)
        >>> b.difference, b.ci95
        (0.5, (0.0, 1.0))
    """
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"seed_bootstrap: draws must be an int >= 1, got {draws!r}")
    keys, a = _success_matrix(runs_a, "a")
    keys_b, b = _success_matrix(runs_b, "b")
    if keys != keys_b:
        raise ValueError("seed_bootstrap: the two variants evaluated other episodes (tasks, episode indices or "
                         "evaluation seeds): their runs do not pair")
    rng = np.random.default_rng(seed)
    # times each episode is drawn [draws, E]: each task's episodes with replacement, as many as it has
    counts = np.zeros((draws, len(keys)))
    tasks = np.array([task for task, _, _ in keys])
    for task in np.unique(tasks):
        columns = np.flatnonzero(tasks == task)
        counts[:, columns] = rng.multinomial(len(columns), np.full(len(columns), 1 / len(columns)), size=draws)

    def resampled_mean(matrix: np.ndarray) -> np.ndarray:
        """``[draws]``: the mean over drawn runs of each drawn run's success on the drawn episodes (summed
        in integer counts, divided once: exact where the rate is)."""
        runs = len(matrix)
        drawn = rng.multinomial(runs, np.full(runs, 1 / runs), size=draws)  # [draws, runs]
        return np.einsum("dr,re,de->d", drawn, matrix, counts) / (runs * len(keys))

    differences = resampled_mean(a) - resampled_mean(b)
    low, high = np.percentile(differences, [2.5, 97.5])
    return SeedBootstrap(difference=float(a.mean() - b.mean()), ci95=(float(low), float(high)),
                         runs=(len(a), len(b)), episodes=len(keys), draws=draws)
