"""Is one evaluation's success rate different from another's? ``aed-rl compare A B``.

:func:`~aed_rl.collectors.evaluate` seeds episode ``e`` of task ``T`` from
``(seed, T, e)`` alone, so two evaluations of the same tasks with the same
evaluation seed run the same episodes, whatever policy they roll out. Their
outcomes then pair up episode by episode, and the exact McNemar test on the
episodes where the two disagree is the sharper test: the episodes that every
policy solves (or none does) carry no information about the difference.
Evaluations of different episodes fall back to the two-proportion z-test on
the pooled counts, which is also reported for paired ones.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path
from typing import Mapping, Sequence

from scipy.stats import binomtest

__all__ = ["EvaluationComparison", "two_proportion_z_test", "mcnemar_exact_p", "compare_evaluations",
           "compare_runs", "common_episodes", "load_episode_records", "format_p", "format_percent"]


def two_proportion_z_test(successes_a: int, episodes_a: int, successes_b: int, episodes_b: int) -> tuple[float, float]:
    """``(z, two-sided p)`` of rate a minus rate b, with the pooled standard error.

    Examples:
        >>> [round(v, 3) for v in two_proportion_z_test(126, 200, 104, 200)]
        [2.225, 0.026]
    """
    for name, s, n in (("a", successes_a, episodes_a), ("b", successes_b, episodes_b)):
        if n < 1 or not 0 <= s <= n:
            raise ValueError(f"two_proportion_z_test: evaluation {name} has {s} successes in {n} episodes")
    pooled = (successes_a + successes_b) / (episodes_a + episodes_b)
    se = math.sqrt(pooled * (1 - pooled) * (1 / episodes_a + 1 / episodes_b))
    if se == 0:  # both all-success or all-failure: no difference to test
        return 0.0, 1.0
    z = (successes_a / episodes_a - successes_b / episodes_b) / se
    return z, math.erfc(abs(z) / math.sqrt(2))


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p: of the episodes the two disagree on, ``only_a`` solved by a alone
    and ``only_b`` by b alone; under "no difference" each is a fair coin flip.

    Examples:
        >>> mcnemar_exact_p(0, 6), mcnemar_exact_p(9, 9)
        (0.03125, 1.0)
    """
    if only_a < 0 or only_b < 0:
        raise ValueError(f"mcnemar_exact_p: counts must be >= 0, got {only_a}, {only_b}")
    return float(binomtest(only_a, only_a + only_b, 0.5).pvalue) if only_a + only_b else 1.0


@dataclass(frozen=True)
class EvaluationComparison:
    """Evaluation a against evaluation b.

    Attributes:
        successes, episodes: ``(a, b)`` counts.
        z, p_unpaired: :func:`two_proportion_z_test`.
        paired: whether every episode of a has its twin in b (same task, index and seed) and back.
        only_a, only_b: paired episodes solved by a alone / by b alone (0 when not paired).
        p_paired: :func:`mcnemar_exact_p` (``None`` when not paired).
    """

    successes: tuple[int, int]
    episodes: tuple[int, int]
    z: float
    p_unpaired: float
    paired: bool
    only_a: int = 0
    only_b: int = 0
    p_paired: float | None = None

    def markdown(self, names: Sequence[str] = ("a", "b")) -> str:
        """A table of the two (labelled a and b, then ``names``) and the tests' lines."""
        lines = ["| | evaluation | success | episodes |", "|---|---|---|---|"]
        lines += [f"| {label} | {name} | {format_percent(s / n)} ({s}) | {n} |"
                  for label, name, s, n in zip("ab", names, self.successes, self.episodes)]
        lines.append(f"\ntwo-proportion z-test: z = {self.z:.2f}, p = {format_p(self.p_unpaired)}")
        if self.paired:
            lines.append(f"paired episodes (same seeds): {self.only_a} solved by a alone, {self.only_b} by b alone; "
                         f"exact McNemar p = {format_p(self.p_paired)}")
        else:
            lines.append("not paired: the two evaluations ran different episodes (tasks, counts or seeds)")
        return "\n".join(lines) + "\n"


def format_percent(rate: float, digits: int = 1) -> str:
    """``rate`` in per cent, rounded half up: 251 / 400 is "62.8 %" whether it comes as ``0.6275`` or as a
    mean of per-task rates that sums to ``0.62749999...`` (binary floats otherwise round the two apart)."""
    return f"{_half_up(100 * rate, digits)} %"


def _half_up(value: float, digits: int) -> Decimal:
    """``value`` to ``digits`` decimals, halves away from zero, read from its shortest repr (so that 62.75 and
    62.749999999 round alike)."""
    exact = Decimal(repr(float(round(value, 9))))  # float: a numpy scalar's repr names its type
    return exact.quantize(Decimal(1).scaleb(-digits), rounding=ROUND_HALF_UP)


def format_points(difference: float) -> str:
    """A difference of rates in points, signed, to one decimal, rounded half away from zero: -0.0275 is "-2.8"
    whether its float came out as -0.0275 or -0.02749999...

    Examples:
        >>> format_points(-0.0275), format_points(0.1 - 0.0725), format_points(0.0)
        ('-2.8', '+2.8', '+0.0')
    """
    exact = _half_up(100 * difference, 1)
    return f"{exact if exact else Decimal('0.0'):+}"


def format_p(value: float) -> str:
    """Three decimals, or two significant digits below 0.001."""
    return f"{value:.3f}" if value >= 0.001 else f"{value:.1e}"


def compare_evaluations(records_a: Sequence[Mapping], records_b: Sequence[Mapping]) -> EvaluationComparison:
    """Compare two evaluations from their episode records (``evaluate(...)["records"]``: dicts with
    ``task``, ``episode``, ``seed``, ``success``; and ``run``, the index of the evaluation a record
    comes from when several are pooled on one side, so that run i of a pairs with run i of b)."""
    outcomes = []
    for name, records in (("a", records_a), ("b", records_b)):
        if not records:
            raise ValueError(f"compare_evaluations: evaluation {name} has no episode records")
        try:
            outcomes.append({(r.get("run", 0), r["task"], r["episode"], r["seed"]): bool(r["success"])
                             for r in records})
        except KeyError as err:
            raise ValueError(f"compare_evaluations: an episode record of evaluation {name} lacks {err}") from None
        if len(outcomes[-1]) != len(records):
            raise ValueError(f"compare_evaluations: evaluation {name} holds {len(records) - len(outcomes[-1])} "
                             "repeated episode(s) (the same run, task, index and seed)")
    a, b = outcomes
    successes, episodes = (sum(a.values()), sum(b.values())), (len(a), len(b))
    z, p = two_proportion_z_test(successes[0], episodes[0], successes[1], episodes[1])
    if a.keys() != b.keys():
        return EvaluationComparison(successes, episodes, z, p, paired=False)
    only_a = sum(a[k] and not b[k] for k in a)
    only_b = sum(b[k] and not a[k] for k in a)
    return EvaluationComparison(successes, episodes, z, p, paired=True, only_a=only_a, only_b=only_b,
                                p_paired=mcnemar_exact_p(only_a, only_b))


def common_episodes(records_a: Sequence[Mapping], records_b: Sequence[Mapping]) -> tuple[list[Mapping], list[Mapping]]:
    """The records of the episodes both evaluations ran (same ``task``, ``episode`` and ``seed``), each side in
    its own order: an evaluation of 10 episodes a task paired with the first 10 of one of 20."""
    def key(record: Mapping) -> tuple:
        return record["task"], record["episode"], record["seed"]

    shared = {key(r) for r in records_a} & {key(r) for r in records_b}
    if not shared:
        raise ValueError("common_episodes: the two evaluations share no episode (task, index and seed)")
    return [r for r in records_a if key(r) in shared], [r for r in records_b if key(r) in shared]


def compare_runs(runs_a: Sequence[Sequence[Mapping]], runs_b: Sequence[Sequence[Mapping]]) -> EvaluationComparison:
    """:func:`compare_evaluations` of several evaluations pooled on each side (one per training seed, say):
    ``runs_a[i]`` and ``runs_b[i]`` are episode-record lists, and run ``i`` of a pairs with run ``i`` of b."""
    return compare_evaluations(*([dict(r, run=i) for i, records in enumerate(runs) for r in records]
                                 for runs in (runs_a, runs_b)))


def load_episode_records(path: str | os.PathLike) -> list[dict]:
    """The episode records of a finished evaluation: its ``results.json``, or the directory holding it."""
    path = Path(path)
    results = path / "results.json" if path.is_dir() else path
    if not results.is_file():
        raise FileNotFoundError(f"{results} not found: not a finished evaluation (aed-rl eval and "
                                f"aed-rl experiment write results.json when every episode has run)")
    try:
        records = json.loads(results.read_text())["records"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise ValueError(f"{results}: not an evaluation's results.json (no 'records' list)") from None
    return records
