from fractions import Fraction

import pytest

from aed_rl.analysis.window_sampling import (
    DEFAULT_SAMPLERS,
    plot_window_sampling,
    start_span_marginal,
    window_sampling_table,
)
from aed_rl.objectives import FixedWindowSampler, StartSpanSampler, interval_distribution


@pytest.mark.parametrize("V", range(2, 11))
def test_start_span_closed_forms_match_the_samplers_exact_distribution(V):
    joint, marginal = interval_distribution(StartSpanSampler(), V)
    assert joint == {(r, d): Fraction(1, (V - 1) * (V - r)) for r in range(1, V) for d in range(1, V - r + 1)}
    assert marginal == start_span_marginal(V)
    assert sum(marginal.values()) == 1


def test_paper_values_for_v8_and_the_table():
    table = window_sampling_table(DEFAULT_SAMPLERS, 8)
    start_span = table["start_span"]
    assert round(100 * start_span["marginal"]["1"], 2) == 37.04 and round(100 * start_span["marginal"]["7"], 2) == 2.04
    assert start_span["marginal_exact"]["7"] == "1/49"  # one start offset (r = 1) of 7, one span of 7
    assert start_span["joint_exact"]["7,1"] == "1/7" and len(start_span["joint"]) == 28
    assert set(table["span_start"]["marginal_exact"].values()) == {"1/7"}
    assert table["fixed"]["joint"] == [[1, 7, 1.0]]


def test_plot_writes_one_png_even_for_a_window_outside_the_papers_support(tmp_path):
    samplers = {"start_span": StartSpanSampler(), "fixed_0": FixedWindowSampler(start=0)}  # r = 0, Delta = V
    path = plot_window_sampling(samplers, 8, tmp_path / "w.png")
    assert path.read_bytes()[:4] == b"\x89PNG"
