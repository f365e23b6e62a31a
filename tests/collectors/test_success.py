import json
import math

import pytest

from aed_rl.analysis import TaskResult, summarize, wilson_interval, write_results


def test_wilson_matches_the_closed_form_and_brackets_the_rate():
    low, high = wilson_interval(3, 20)
    z = 1.959964
    p, n = 0.15, 20
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert (low, high) == pytest.approx((centre - half, centre + half))
    assert low < p < high
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0) and wilson_interval(10, 10)[0] > 0.6
    assert wilson_interval(0, 10)[0] == 0.0
    with pytest.raises(ValueError, match="successes <= trials"):
        wilson_interval(11, 10)


def test_summary_means_over_tasks_and_records_failures(tmp_path):
    results = [TaskResult("reach", 10, 10, [40] * 10),
               TaskResult("push", 1, 4, [100, 120, 80, 60], ["MujocoException: unstable at step 12"])]
    summary = summarize(results)
    assert summary["mean_success_rate"] == pytest.approx((1.0 + 0.25) / 2)  # not pooled 11/14
    assert summary["tasks"]["push"]["mean_length"] == 90
    json_path, md_path = write_results(summary, tmp_path, "eval")
    assert json.loads(json_path.read_text())["tasks"]["push"]["failures"] == ["MujocoException: unstable at step 12"]
    table = md_path.read_text()
    assert "| reach | 100 % |" in table and "| push | 25 % |" in table and "62.5 %" in table
