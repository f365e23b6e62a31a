"""The t interval of per-seed differences: hand-computed cases, and what pairing the seeds buys."""
import math

import pytest

from aed_rl.analysis.bootstrap import seed_bootstrap
from aed_rl.analysis.seed_pairs import seed_pairs


def _run(solved, of=20, task="reach-v3"):
    """One run's episode records: its first ``solved`` of ``of`` episodes succeed."""
    return [{"task": task, "episode": e, "seed": 100 + e, "success": e < solved} for e in range(of)]


def test_three_seeds_by_hand():
    # d = 0.1, 0.1, 0.2: mean 2/15, sd sqrt(3 / 900), standard error 1/30, so t = 4 with 2 degrees of freedom;
    # there the t distribution's tail is (1 - t / sqrt(t^2 + 2)) / 2, so p = 1 - 4 / sqrt(18), and the
    # interval's half width is t(0.975, 2) = 4.3027 standard errors
    pairs = seed_pairs([_run(7, 10), _run(8, 10), _run(9, 10)], [_run(6, 10), _run(7, 10), _run(7, 10)])
    assert pairs.differences == pytest.approx((0.1, 0.1, 0.2))
    assert pairs.difference == pytest.approx(2 / 15)
    assert pairs.p == pytest.approx(1 - 4 / math.sqrt(18))
    assert pairs.ci95 == pytest.approx((2 / 15 - 4.302653 / 30, 2 / 15 + 4.302653 / 30), abs=1e-6)
    assert pairs.line() == ("+13.3 points, 95 % CI [-1.0, +27.7], paired t-test p = 0.057 "
                            "(3 seeds paired: +10.0, +10.0, +20.0)")


def test_the_same_difference_on_every_seed_is_a_point():
    pairs = seed_pairs([_run(8), _run(12)], [_run(6), _run(10)])
    assert pairs.difference == pytest.approx(0.1) and pairs.ci95 == pytest.approx((0.1, 0.1)) and math.isnan(pairs.p)
    # in floats the mean of three differences of 0.1 is 0.10000000000000002, their sd 1e-17, and p 1e-32
    pairs = seed_pairs([_run(7, 10), _run(8, 10), _run(9, 10)], [_run(6, 10), _run(7, 10), _run(8, 10)])
    assert pairs.ci95[0] == pairs.ci95[1] and math.isnan(pairs.p)


def test_seeds_that_lift_both_variants_are_no_spread_once_paired():
    # seed 2 lifts both variants by 40 points; a leads b by 10-15 on every seed. Resampled independently the
    # seeds' spread swamps the lead; paired, it is gone
    runs_a, runs_b = [_run(10), _run(14), _run(18)], [_run(8), _run(12), _run(15)]
    paired, unpaired = seed_pairs(runs_a, runs_b), seed_bootstrap(runs_a, runs_b, draws=4000)
    assert paired.difference == pytest.approx(unpaired.difference)
    assert paired.ci95[0] > 0 > unpaired.ci95[0]
    assert paired.ci95[1] - paired.ci95[0] < (unpaired.ci95[1] - unpaired.ci95[0]) / 2


def test_bad_input_is_refused_by_name():
    with pytest.raises(ValueError, match="a has 2 runs and b 3"):
        seed_pairs([_run(1), _run(2)], [_run(1), _run(2), _run(3)])
    with pytest.raises(ValueError, match="at least 2 paired seeds, got 1"):
        seed_pairs([_run(1)], [_run(2)])
    with pytest.raises(ValueError, match="run 1 of variant b has no episode records"):
        seed_pairs([_run(1), _run(2)], [_run(1), []])
    with pytest.raises(ValueError, match=r"run 1 of a ran tasks \['reach-v3'\] and run 1 of b \['push-v3'\]"):
        seed_pairs([_run(1), _run(2)], [_run(1), _run(2, task="push-v3")])
    with pytest.raises(ValueError, match="lacks 'success'"):
        seed_pairs([_run(1), [{"task": "reach-v3"}]], [_run(1), _run(2)])
