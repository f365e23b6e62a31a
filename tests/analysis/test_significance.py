import json
import math

import pytest

from aed_rl.analysis import compare_evaluations, compare_runs, mcnemar_exact_p, two_proportion_z_test
from aed_rl.analysis.significance import format_percent
from aed_rl.cli import main


def _records(outcomes, seed_offset=0):
    """Episode records of one task: ``outcomes[e]`` is episode e's success."""
    return [{"task": "reach-v3", "episode": e, "seed": 100 + e + seed_offset, "success": s, "length": 10}
            for e, s in enumerate(outcomes)]


def test_z_test_by_hand():
    # 6/10 vs 3/10: pooled 0.45, se = sqrt(0.45 * 0.55 * 0.2) = 0.2225, z = 0.3 / 0.2225
    z, p = two_proportion_z_test(6, 10, 3, 10)
    assert z == pytest.approx(0.3 / math.sqrt(0.45 * 0.55 * 0.2))
    assert p == pytest.approx(math.erfc(z / math.sqrt(2)))
    assert two_proportion_z_test(3, 10, 6, 10)[0] == pytest.approx(-z)
    assert two_proportion_z_test(10, 10, 5, 5) == (0.0, 1.0)
    with pytest.raises(ValueError, match="evaluation b has 6 successes in 5 episodes"):
        two_proportion_z_test(1, 2, 6, 5)


def test_percent_rounds_half_up_as_the_counts_do():
    # 251 / 400 is 62.75 %, but 100 * 0.6275 is 62.74999... in binary floats, which plain formatting rounds down
    assert f"{100 * (251 / 400):.1f}" == "62.7"
    assert format_percent(251 / 400) == "62.8 %"
    assert format_percent(0.125, 0) == "13 %" and format_percent(0.0) == "0.0 %" and format_percent(1.0) == "100.0 %"
    assert format_percent(1 / 3, 2) == "33.33 %"


def test_mcnemar_counts_only_the_disagreements():
    # 5 disagreements all one way: p = 2 * 0.5**5
    assert mcnemar_exact_p(5, 0) == pytest.approx(2 * 0.5 ** 5)
    assert mcnemar_exact_p(0, 0) == 1.0


def test_same_episodes_pair_up_and_different_ones_do_not():
    a = _records([1, 1, 1, 1, 1, 0, 0, 0])
    b = _records([1, 1, 1, 0, 0, 0, 0, 1])
    paired = compare_evaluations(a, b)
    assert paired.paired and (paired.only_a, paired.only_b) == (2, 1)
    assert paired.successes == (5, 4) and paired.episodes == (8, 8)
    assert paired.p_paired == pytest.approx(mcnemar_exact_p(2, 1))
    other_seeds = compare_evaluations(a, _records([1, 1, 1, 0, 0, 0, 0, 1], seed_offset=1))
    assert not other_seeds.paired and other_seeds.p_paired is None
    assert other_seeds.p_unpaired == pytest.approx(paired.p_unpaired)
    with pytest.raises(ValueError, match="evaluation b lacks 'seed'"):
        compare_evaluations(a, [{"task": "reach-v3", "episode": 0, "success": True}])
    # an episode logged twice (with another outcome) would be counted once, the last: refused
    with pytest.raises(ValueError, match=r"evaluation a holds 3 repeated episode\(s\)"):
        compare_evaluations(a + [dict(r, success=not r["success"]) for r in a[:3]], b)


def test_pooled_runs_pair_run_by_run():
    # the same episodes in both runs: run 0 of a pairs with run 0 of b, never with run 1
    a0, a1 = _records([1, 0, 0, 0]), _records([1, 1, 1, 1])
    b0, b1 = _records([0, 1, 0, 0]), _records([1, 1, 1, 1])
    c = compare_runs([a0, a1], [b0, b1])
    assert c.paired and c.episodes == (8, 8) and c.successes == (5, 5)
    assert (c.only_a, c.only_b) == (1, 1)  # crossed (a0 with b1, a1 with b0) it would be (3, 3)
    assert not compare_runs([a0], [b0, b1]).paired  # a run missing on one side: the episodes differ


def test_compare_command_reads_two_evaluations(tmp_path, capsys):
    for name, outcomes in (("a", [1, 1, 1, 1, 0, 0]), ("b", [0, 0, 0, 0, 0, 0])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps({"records": _records(outcomes)}))
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b" / "results.json")]) == 0
    out = capsys.readouterr().out
    assert "paired by seed" not in out  # one seed a side
    assert "| 66.7 % (4) | 6 |" in out and "4 solved by a alone, 0 by b alone" in out
    assert f"McNemar p = {2 * 0.5 ** 4:.3f}" in out
    # two runs a side (e.g. two training seeds), pooled; run i of a pairs with run i of b
    assert main(["compare", f"{tmp_path / 'a'},{tmp_path / 'a'}", f"{tmp_path / 'b'},{tmp_path / 'b'}"]) == 0
    out = capsys.readouterr().out
    assert "8 solved by a alone, 0 by b alone" in out
    assert "difference a - b: +66.7 points" in out and "2 vs 2 runs, 6 episodes each" in out
    # both seeds differ by 4 of 6: a point, and no t-test
    assert ("paired by seed (evaluation i of a with evaluation i of b): +66.7 points, 95 % CI [+66.7, +66.7], "
            "paired t-test p = nan (2 seeds paired: +66.7, +66.7)") in out
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "missing")]) == 2
    assert "missing not found: not a finished evaluation" in capsys.readouterr().err
    # the same indices and seeds on other goal variations: the note says the pairs are not the same episodes
    settings = {"seed": 0, "task_set_seed": 1, "max_steps": 250, "env_kwargs": {"image_size": 64}}
    for name, task_set_seed in (("a", 1), ("b", 0)):
        results = tmp_path / name / "results.json"
        results.write_text(json.dumps({**json.loads(results.read_text()),
                                       "settings": {**settings, "task_set_seed": task_set_seed}}))
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    assert "note: the evaluations ran under other settings (task_set_seed: 1, 0)" in capsys.readouterr().out
    results.write_text(json.dumps({**json.loads(results.read_text()), "settings": {**settings, "envs": 1}}))
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    assert "note:" not in capsys.readouterr().out  # envs=1 is what a log without it ran


def test_common_episodes_pair_a_shorter_evaluation_with_the_first_episodes_of_a_longer_one(tmp_path, capsys):
    from aed_rl.analysis.significance import common_episodes

    short, long = _records([1, 0, 1]), _records([0, 0, 1, 1, 1, 1])
    a, b = common_episodes(short, long)
    assert a == short and b == long[:3]
    paired = compare_evaluations(a, b)
    assert paired.paired and (paired.only_a, paired.only_b) == (1, 0)
    with pytest.raises(ValueError, match="share no episode"):
        common_episodes(short, _records([1, 0, 1], seed_offset=1))
    for name, records in (("short", short), ("long", long)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps({"records": records}))
    assert main(["compare", str(tmp_path / "short"), str(tmp_path / "long")]) == 0
    assert "not paired" in capsys.readouterr().out
    assert main(["compare", "--common", str(tmp_path / "short"), str(tmp_path / "long")]) == 0
    out = capsys.readouterr().out
    assert "| 66.7 % (2) | 3 |" in out and "| 33.3 % (1) | 3 |" in out and "1 solved by a alone, 0 by b alone" in out
    assert main(["compare", "--common", f"{tmp_path / 'short'},{tmp_path / 'short'}", str(tmp_path / "long")]) == 2
    assert "--common pairs evaluation i of a with evaluation i of b: 2 against 1" in capsys.readouterr().err


def test_the_compare_command_breaks_the_episodes_down_by_task(tmp_path, capsys):
    def records(task, outcomes):
        return [dict(r, task=task) for r in _records(outcomes)]

    sides = {"a": records("reach-v3", [1, 1, 0]) + records("push-v3", [0, 0, 1]),
             "b": records("reach-v3", [1, 0, 0]) + records("push-v3", [1, 1, 1])}
    for name, recs in sides.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps({"records": recs}))
    assert main(["compare", "--by-task", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "| reach-v3 | 2/3 | 1/3 | 1 / 0 |" in out and "| push-v3 | 1/3 | 3/3 | 0 / 2 |" in out
