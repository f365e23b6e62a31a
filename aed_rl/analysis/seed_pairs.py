"""Two variants trained on the same seeds: the Student t interval of their per-seed differences.

A training seed fixes more than a variant's initial weights. The frozen stages (the video VAE, the conv
target encoder) are trained once per dataset and seed and cached under that key, so every variant of seed
``s`` sees through the same eyes. A seed that lifts one variant can then lift the other, and
:mod:`aed_rl.analysis.bootstrap`, which resamples the two variants' seeds independently, counts that shared
lift as spread.

Pairing run ``s`` of variant a with run ``s`` of variant b removes it. The difference of the two runs' rates,
``d_s``, carries everything that varies from seed to seed and the noise of the episodes both ran, so the
mean of ``n`` of them has the t interval with ``n - 1`` degrees of freedom,
``mean(d) +- t(0.975, n - 1) * sd(d) / sqrt(n)``, and the paired t-test its p. Both hold whether or not the
seeds co-vary. Where they co-vary the interval is narrower than the unpaired bootstrap's; where they do not,
it can be wider: at 3 seeds, ``t(0.975, 2)`` is 4.30.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction

from scipy.stats import t as student_t

from aed_rl.analysis.significance import format_points

__all__ = ["SeedPairs", "seed_pairs"]


@dataclass(frozen=True)
class SeedPairs:
    """Variant a's success minus variant b's, run ``s`` against run ``s``.

    Attributes:
        differences: ``d_s``, run s of a's success rate minus run s of b's, over each run's episodes.
        difference: their mean.
        ci95: ``(low, high)``, the t interval of the mean (a point where every ``d_s`` is the same).
        p: the two-sided paired t-test of a mean difference of 0 (``nan`` where every ``d_s`` is the same).
    """

    differences: tuple[float, ...]
    difference: float
    ci95: tuple[float, float]
    p: float

    def line(self) -> str:
        """One line in points, e.g. ``+3.2 points, 95 % CI [+1.9, +4.5], paired t-test p = 0.009 (3 seeds
        paired: +3.6, +3.4, +2.6)``."""
        low, high = self.ci95
        each = ", ".join(map(format_points, self.differences))
        return (f"{format_points(self.difference)} points, 95 % CI [{format_points(low)}, {format_points(high)}], "
                f"paired t-test p = {self.p:.2g} ({len(self.differences)} seeds paired: {each})")


def _rate(records: Sequence[Mapping], side: str, i: int) -> Fraction:
    """Exact, so that equal differences are equal and their spread exactly 0 (in floats, the mean of three
    equal differences can miss them by 1e-17, which would make a t-test p of 1e-32)."""
    if not records:
        raise ValueError(f"seed_pairs: run {i} of variant {side} has no episode records")
    try:
        return Fraction(sum(bool(r["success"]) for r in records), len(records))
    except KeyError as err:
        raise ValueError(f"seed_pairs: an episode record of run {i} of variant {side} lacks {err}") from None


def seed_pairs(runs_a: Sequence[Sequence[Mapping]], runs_b: Sequence[Sequence[Mapping]]) -> SeedPairs:
    """The mean of the per-seed differences of two variants, with its t interval (module doc).

    Args:
        runs_a, runs_b: per training seed, in the same order on both sides, its run's episode records
            (``success``); at least two seeds.

    Raises:
        ValueError: fewer than two seeds, other numbers of runs on the two sides, a run without records, or
            a pair of runs on other tasks.

    Examples:
        >>> def run(solved, of=10):
        ...     return [{"success": e < solved} for e in range(of)]
        >>> pairs = seed_pairs([run(7), run(8), run(9)], [run(6), run(7), run(7)])
        >>> [round(d, 2) for d in pairs.differences], round(pairs.difference, 4)
        ([0.1, 0.1, 0.2], 0.1333)
    """
    if len(runs_a) != len(runs_b):
        raise ValueError(f"seed_pairs: run s of a pairs with run s of b, but a has {len(runs_a)} runs and b "
                         f"{len(runs_b)}")
    if len(runs_a) < 2:
        raise ValueError(f"seed_pairs: a t interval needs at least 2 paired seeds, got {len(runs_a)}")
    exact = [_rate(a, "a", i) - _rate(b, "b", i) for i, (a, b) in enumerate(zip(runs_a, runs_b))]
    for i, (a, b) in enumerate(zip(runs_a, runs_b)):
        tasks_a, tasks_b = ({r.get("task") for r in run} for run in (a, b))
        if tasks_a != tasks_b:
            raise ValueError(f"seed_pairs: run {i} of a ran tasks {sorted(map(str, tasks_a))} and run {i} of b "
                             f"{sorted(map(str, tasks_b))}: their rates do not pair")
    n = len(exact)
    mean = sum(exact) / n
    variance = sum((d - mean) ** 2 for d in exact) / (n - 1)  # in fractions: exactly 0 when every d_s is equal
    differences, mean = tuple(map(float, exact)), float(mean)
    if variance == 0:
        return SeedPairs(differences, mean, (mean, mean), math.nan)
    se = math.sqrt(variance) / math.sqrt(n)
    half = float(student_t.ppf(0.975, n - 1)) * se
    p = 2 * student_t.sf(abs(mean) / se, n - 1)
    return SeedPairs(differences, mean, (mean - half, mean + half), float(p))
