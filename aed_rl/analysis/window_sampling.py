"""The exact window distributions of the MT interval samplers (paper App. H.3, Fig. 14).

Each sampler states its exact ``P(r, Delta)``
(:func:`~aed_rl.objectives.interval_distribution`); nothing here samples.
For Start->Span the paper gives the closed forms

    P(r, Delta) = 1 / ((V - 1)(V - r)),  1 <= r <= V - 1, 1 <= Delta <= V - r   (Eq. 12)
    P(Delta)    = 1 / (V - 1) sum_{r=1}^{V-Delta} 1 / (V - r)                    (Eq. 13)

(:func:`start_span_marginal`): for ``V = 8``, ``P(Delta=1) = 37.04 %`` and ``P(Delta=7) = 2.04 %``.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from fractions import Fraction
from pathlib import Path

import numpy as np

from aed_rl.analysis.plotting import annotated_heatmap, save_figure, subplots
from aed_rl.objectives import FixedWindowSampler, IntervalSampler, SpanStartSampler, StartSpanSampler
from aed_rl.objectives import interval_distribution

__all__ = ["DEFAULT_SAMPLERS", "start_span_marginal", "window_sampling_table", "plot_window_sampling"]

#: The App. H.2 temporal-sampling ablation's samplers that draw windows ("none" draws none).
DEFAULT_SAMPLERS: dict[str, IntervalSampler] = {
    "start_span": StartSpanSampler(), "span_start": SpanStartSampler(), "fixed": FixedWindowSampler(),
}


def start_span_marginal(intervals: int) -> dict[int, Fraction]:
    """Eq. 13: Start->Span's ``P(Delta)`` in closed form.

    Examples:
        >>> {d: round(100 * float(p), 2) for d, p in start_span_marginal(8).items() if d in (1, 7)}
        {1: 37.04, 7: 2.04}
    """
    V = intervals
    return {d: Fraction(1, V - 1) * sum((Fraction(1, V - r) for r in range(1, V - d + 1)), Fraction(0))
            for d in range(1, V)}


def window_sampling_table(samplers: Mapping[str, IntervalSampler], intervals: int) -> dict:
    """JSON-ready exact distributions: per sampler, ``joint`` ``[[r, Delta, P], ...]`` and ``marginal`` ``{Delta: P}``.

    Probabilities are floats; ``*_exact`` repeat them as fractions (``"1/42"``).

    Examples:
        >>> table = window_sampling_table({"start_span": StartSpanSampler()}, 3)
        >>> table["start_span"]["marginal_exact"]
        {'1': '3/4', '2': '1/4'}
    """
    table = {}
    for name, sampler in samplers.items():
        joint, marginal = interval_distribution(sampler, intervals)
        table[name] = {
            "sampler": repr(sampler),
            "joint": [[r, d, float(p)] for (r, d), p in sorted(joint.items())],
            "joint_exact": {f"{r},{d}": str(p) for (r, d), p in sorted(joint.items())},
            "marginal": {str(d): float(p) for d, p in sorted(marginal.items())},
            "marginal_exact": {str(d): str(p) for d, p in sorted(marginal.items())},
        }
    return table


def plot_window_sampling(samplers: Mapping[str, IntervalSampler], intervals: int, path: str | os.PathLike, *,
                         actions_per_interval: int = 4) -> Path:
    """One row per sampler: ``P(Delta)`` bars (upper axis: action records ``k Delta``) and the ``P(r, Delta)`` map.

    Values are percentages; blank cells of the map are invalid windows (``r + Delta > V``) or never drawn.
    """
    V, k = intervals, actions_per_interval
    fig, axes = subplots(len(samplers), 2, figsize=(10, 3.2 * len(samplers)), squeeze=False)
    for (name, sampler), (bars, grid) in zip(samplers.items(), axes):
        joint, marginal = interval_distribution(sampler, V)
        # the paper's support r, Delta in 1..V-1, widened to whatever else the sampler draws
        starts = list(range(min([1, *(r for r, _ in joint)]), V))
        spans = np.arange(1, max([V - 1, *(d for _, d in joint)]) + 1)
        heights = [100 * float(marginal.get(int(d), 0)) for d in spans]
        drawn = bars.bar(spans, heights, color="tab:blue")
        bars.bar_label(drawn, fmt="%.2f", fontsize=7)
        bars.set_ylim(0, 1.15 * max(heights))
        bars.set_xticks(spans)
        bars.set_xlabel("span Delta (visual intervals)")
        bars.set_ylabel("P(Delta) (%)")
        bars.set_title(f"{name}: marginal span distribution, V={V}", fontsize=9)
        top = bars.secondary_xaxis("top", functions=(lambda x: x * k, lambda x: x / k))
        top.set_xticks(spans * k)
        top.set_xlabel(f"action records (k Delta, k={k})", fontsize=8)
        values = np.full((len(starts), len(spans)), np.nan)
        for (r, d), p in joint.items():
            values[starts.index(r), d - 1] = 100 * float(p)
        image = annotated_heatmap(grid, values, starts, spans.tolist(), fmt="{:.2f}", cmap="magma", vmin=0)
        grid.set_xlabel("span Delta")
        grid.set_ylabel("start offset r")
        grid.set_title(f"{name}: joint P(r, Delta) (%)", fontsize=9)
        fig.colorbar(image, ax=grid)
    return save_figure(fig, path)
