import json
import math

import pytest

from aed_rl.analysis import TaskResult, summarize, wilson_interval
from aed_rl.analysis.comparison import RunOutcome, compare_variants, pool_evaluations, write_comparison


def _seed(**counts):
    return summarize([TaskResult(task, s, n) for task, (s, n) in counts.items()])


def test_pooling_means_over_seeds_and_pools_every_episode_into_one_wilson_interval():
    # seed 0: reach 3/4, push 1/4 (mean 0.5); seed 1: reach 4/4, push 2/6 (mean (1 + 1/3) / 2 = 2/3)
    pooled = pool_evaluations([_seed(reach=(3, 4), push=(1, 4)), _seed(reach=(4, 4), push=(2, 6))])
    assert pooled["per_seed"] == pytest.approx([0.5, 2 / 3])
    assert pooled["mean_success_rate"] == pytest.approx(7 / 12)  # not the pooled 10/18
    assert (pooled["successes"], pooled["episodes"], pooled["seeds"]) == (10, 18, 2)
    # Wilson 95 % of 10/18: centre (p + z^2/2n) / (1 + z^2/n), half-width z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n)
    assert pooled["ci95"] == pytest.approx([0.3372, 0.7544], abs=1e-4)
    assert pooled["ci95"] == pytest.approx(list(wilson_interval(10, 18)))
    assert pooled["tasks"]["reach"] == {"success_rate": 7 / 8, "ci95": pytest.approx(list(wilson_interval(7, 8))),
                                        "successes": 7, "episodes": 8}
    assert pooled["tasks"]["push"]["successes"] == 3 and pooled["tasks"]["push"]["episodes"] == 10
    assert pool_evaluations([])["mean_success_rate"] is None


def test_comparison_report_lists_variants_tasks_and_runs(tmp_path):
    outcomes = [RunOutcome("full", 0, "evaluated", "runs/a", 10, 10, 60.0, _seed(reach=(3, 4), push=(1, 4))),
                RunOutcome("full", 1, "evaluated", "runs/b", 10, 10, 120.0, _seed(reach=(4, 4), push=(2, 6))),
                RunOutcome("-MT", 0, "partial", "runs/c", 4, 10, 20.0)]
    variants = compare_variants(outcomes, ["full", "-MT"])
    assert variants["-MT"]["mean_success_rate"] is None and variants["-MT"]["runs"][0]["status"] == "partial"
    paths = write_comparison({"experiment": "demo", "description": "d", "settings": {"budget": "10 steps"},
                              "variants": variants}, tmp_path)
    assert [p.name for p in paths] == ["results.json", "results.md", "results.png"]
    assert json.loads(paths[0].read_text())["variants"]["full"]["episodes"] == 18
    md = paths[1].read_text()
    assert "- budget: 10 steps" in md
    assert "| full | 58.3 % | 34–75 % | 50 %, 67 % (2/2 seeds) | 18 | 10 | 90 s |" in md
    assert "| reach | 88 % (7/8) | - |" in md and "| -MT | 0 | partial | 4/10 |" in md


def _evaluated(outcomes: list[bool], *, seed: int = 0) -> dict:
    """An evaluation summary of reach episodes 0.. with these outcomes and their episode records."""
    summary = _seed(reach=(sum(outcomes), len(outcomes)))
    summary["records"] = [{"task": "reach", "episode": e, "seed": 1000 * seed + e, "success": s}
                          for e, s in enumerate(outcomes)]
    return summary


def test_every_variant_is_tested_against_the_first_on_the_seeds_both_evaluated(tmp_path):
    outcomes = [RunOutcome("full", 0, "evaluated", evaluation=_evaluated([False] * 6)),
                RunOutcome("aed", 0, "evaluated", evaluation=_evaluated([True] * 6)),
                RunOutcome("aed", 1, "evaluated", evaluation=_evaluated([True] * 6)),  # full has no seed 1
                RunOutcome("other", 0, "evaluated", evaluation=_evaluated([True] * 6, seed=7)),
                RunOutcome("late", 1, "evaluated", evaluation=_evaluated([True] * 6))]
    variants = compare_variants(outcomes, ["full", "aed", "other", "late"])
    assert "vs_reference" not in variants["full"] and variants["late"]["vs_reference"] is None
    aed = variants["aed"]["vs_reference"]
    # 6 of 6 against 0 of 6, the same episodes: all 6 disagree, each a fair coin under H0 -> p = 2 / 2^6;
    # z = 1 / sqrt(0.25 * (1/6 + 1/6)) = 3.464, p = erfc(z / sqrt 2) = 5.3e-4
    assert (aed["seeds"], aed["successes"], aed["episodes"], aed["paired"]) == ([0], [6, 0], [6, 6], True)
    assert (aed["only_variant"], aed["only_reference"], aed["p_paired"]) == (6, 0, 0.03125)
    assert aed["z"] == pytest.approx(3.4641, abs=1e-4) and aed["p_unpaired"] == pytest.approx(5.32e-4, abs=1e-6)
    assert variants["other"]["vs_reference"]["paired"] is False  # other episode seeds
    md = write_comparison({"experiment": "x", "variants": variants}, tmp_path)[1].read_text()
    assert "## Against full (same seeds; paired: the same episodes)" in md
    assert aed["bootstrap"] == {"difference": 1.0, "ci95": [1.0, 1.0], "draws": 10_000}  # no draw can differ
    assert aed["seed_pairs"] is None  # one seed in common
    assert "| aed | 0 | 100.0 % vs 0.0 % | 5.3e-04 | 6 / 0 | 0.031 | +100.0 [+100.0, +100.0] | - |" in md
    against = md.split("## Against")[1].split("## Runs")[0]
    assert "| other | 0 | 100.0 % vs 0.0 % | 5.3e-04 | not paired | - | - | - |" in against and "| late |" not in against
    # a first variant that has not been evaluated yet leaves the reference to the next one
    variants = compare_variants([RunOutcome("todo", 0, "not started"), *outcomes[:2]], ["todo", "full", "aed"])
    assert "vs_reference" not in variants["full"] and variants["aed"]["vs_reference"]["reference"] == "full"


def test_two_seeds_in_common_get_the_t_interval_of_their_differences(tmp_path):
    outcomes = [RunOutcome("full", s, "evaluated", evaluation=_evaluated([False] * 6, seed=s)) for s in (0, 1)]
    outcomes += [RunOutcome("aed", 0, "evaluated", evaluation=_evaluated([True] * 4 + [False] * 2)),
                 RunOutcome("aed", 1, "evaluated", evaluation=_evaluated([True] * 6, seed=1))]
    pairs = compare_variants(outcomes, ["full", "aed"])["aed"]["vs_reference"]["seed_pairs"]
    # d = 2/3 and 1: mean 5/6, standard error 1/6, so t = 5 with 1 degree of freedom (a Cauchy distribution:
    # p = 1 - 2 atan(5) / pi), and the half width t(0.975, 1) = 12.706 standard errors
    assert pairs["differences"] == pytest.approx([2 / 3, 1.0]) and pairs["difference"] == pytest.approx(5 / 6)
    assert pairs["p"] == pytest.approx(1 - 2 * math.atan(5) / math.pi)
    assert pairs["ci95"] == pytest.approx([5 / 6 - 12.7062 / 6, 5 / 6 + 12.7062 / 6], abs=1e-4)
    md = write_comparison({"experiment": "x", "variants": compare_variants(outcomes, ["full", "aed"])},
                          tmp_path)[1].read_text()
    assert "| -128.4 to +295.1, p = 0.126 |" in md
