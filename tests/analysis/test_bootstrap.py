"""The hierarchical (seeds, then episodes) bootstrap of a difference in mean success: hand-computed cases."""
import math

import pytest

from aed_rl.analysis.bootstrap import seed_bootstrap


def _run(outcomes, task="reach-v3"):
    """One run's episode records of one task: ``outcomes[e]`` is episode e's success."""
    return [{"task": task, "episode": e, "seed": 100 + e, "success": bool(s)} for e, s in enumerate(outcomes)]


def test_the_same_run_on_both_sides_differs_by_exactly_zero():
    run = _run([1, 0, 1, 1, 0] * 20)
    result = seed_bootstrap([run], [run], draws=500)
    assert result.difference == 0.0 and result.ci95 == (0.0, 0.0)  # the episodes pair: every draw gives 0
    assert result.runs == (1, 1) and result.episodes == 100 and result.draws == 500


def test_seeds_that_disagree_widen_the_interval_however_many_episodes_they_ran():
    # each variant: one seed solves all 500 episodes, the other none. The drawn mean of a side is 1, 0.5 or 0
    # with probabilities 1/4, 1/2, 1/4, so the difference is -1 with probability 1/16 > 2.5 %: the interval
    # is [-1, 1]. The pooled episodes (500 of 1000 on both sides) would give a Wilson interval of +-3 points.
    solved, failed = _run([1] * 500), _run([0] * 500)
    result = seed_bootstrap([solved, failed], [failed, solved], draws=4000, seed=1)
    assert result.difference == 0.0 and result.ci95 == (-1.0, 1.0)


def test_one_run_a_side_matches_the_paired_difference_normal_interval():
    # 200 paired episodes: 30 solved by a alone, 10 by b alone, 60 by both. d = 0.1; the paired standard error
    # sqrt((p10 + p01 - d^2) / n) = sqrt(0.19 / 200)
    a = _run([1] * 30 + [0] * 10 + [1] * 60 + [0] * 100)
    b = _run([0] * 30 + [1] * 10 + [1] * 60 + [0] * 100)
    result = seed_bootstrap([a], [b], draws=20_000, seed=2)
    se = math.sqrt(0.19 / 200)
    assert result.difference == pytest.approx(0.1)
    assert result.ci95[0] == pytest.approx(0.1 - 1.96 * se, abs=0.01)
    assert result.ci95[1] == pytest.approx(0.1 + 1.96 * se, abs=0.01)


def test_episodes_are_drawn_within_their_task_so_each_task_keeps_its_weight():
    # a solves every reach episode and no push one; b the other way round, and reach has 3x the episodes. Each
    # task keeps its own count in every draw, so every draw's difference is (30 - 10) / 40 = 0.5 exactly
    a = _run([1] * 30) + _run([0] * 10, task="push-v3")
    b = _run([0] * 30) + _run([1] * 10, task="push-v3")
    result = seed_bootstrap([a], [b], draws=300)
    assert result.difference == pytest.approx(0.5) and result.ci95 == pytest.approx((0.5, 0.5))
    assert "+50.0 points, 95 % CI [+50.0, +50.0]" in result.line() and "1 vs 1 runs, 40 episodes" in result.line()


def test_the_same_seed_gives_the_same_interval():
    runs_a = [_run([1, 0] * 50), _run([1, 1, 0, 0] * 25), _run([0, 1, 1, 1] * 25)]
    runs_b = [_run([0, 1, 0, 0] * 25), _run([1, 0, 0, 0] * 25)]
    first, again = seed_bootstrap(runs_a, runs_b, seed=3), seed_bootstrap(runs_a, runs_b, seed=3)
    assert first == again and first.runs == (3, 2)
    assert first.difference == pytest.approx((0.5 + 0.5 + 0.75) / 3 - (0.25 + 0.25) / 2)
    assert first.ci95[0] < first.difference < first.ci95[1]


def test_runs_that_do_not_pair_or_lack_records_are_refused_naming_the_run():
    run = _run([1, 0, 1])
    with pytest.raises(ValueError, match="run 1 of variant a evaluated other episodes"):
        seed_bootstrap([run, run[:2]], [run])
    with pytest.raises(ValueError, match="the two variants evaluated other episodes"):
        seed_bootstrap([run], [_run([1, 0, 1], task="push-v3")])
    with pytest.raises(ValueError, match=r"run 0 of variant b holds 1 repeated episode\(s\)"):
        seed_bootstrap([run], [run + run[:1]])
    with pytest.raises(ValueError, match="variant b has no evaluated run"):
        seed_bootstrap([run], [])
    with pytest.raises(ValueError, match="run 0 of variant a lacks 'success'"):
        seed_bootstrap([[{"task": "reach-v3", "episode": 0, "seed": 1}]], [run])
    with pytest.raises(ValueError, match="draws must be an int >= 1"):
        seed_bootstrap([run], [run], draws=0)
