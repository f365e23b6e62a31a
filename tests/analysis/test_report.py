import json

import pytest

from aed_rl.analysis.report import parse_families, run_analyses
from aed_rl.cli import COMMANDS, main

FIGURES = ("retrieval_frequency.png", "skill_similarity.png", "window_sampling_V4.png", "window_sampling_V8.png",
           "composition.png", "reconstructions.png")


def _strict_json(path):
    def refuse(name):
        raise ValueError(f"{path} holds {name}: not strict JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_analyze_command_end_to_end(runs, tmp_path, capsys):
    assert "analyze" in COMMANDS
    out = tmp_path / "analysis"
    code = main(["analyze", str(runs["full"]), "--dataset", str(runs["dataset"]), "--out", str(out),
                 "--windows-per-task", "6", "--skill-families", "task-0=pick,task-1=push", "--threads", "1"])
    assert code == 0
    assert "analysis.md" in capsys.readouterr().out
    for name in FIGURES:
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    report = _strict_json(out / "analysis.json")
    assert sorted(report["files"]) == sorted(["analysis.json", "analysis.md", *FIGURES])
    assert report["checkpoint"]["step"] == 3 and report["dataset"]["model_windows"] == 12
    assert set(report["retrieval"]["tasks"]) == {"task-0", "task-1"}
    assert set(report["similarity"]["results"]) == {"content/interval", "content/window", "e_v/interval",
                                                    "e_v/window"}
    assert report["window_sampling"]["intervals"]["8"]["start_span_matches_eq_app_window_marginal"]
    assert report["composition"]["theorem1"]["holds"] and report["composition"]["windows"] > 0
    rec = report["reconstruction"]
    assert rec["frames"] == report["dataset"]["steps"] and 0 < rec["moving_fraction"] < 1  # all of a tiny dataset
    f = rec["moving_fraction"]
    assert rec["all"] == pytest.approx(f * rec["moving"] + (1 - f) * rec["static"], rel=1e-4)
    markdown = (out / "analysis.md").read_text()
    for heading in ("## 1. Retrieval", "## 2. Cross-task", "## 3. Window-sampling", "## 4. Direct vs composed",
                    "## 5. Reliance on the action history and the other inputs", "## 6. What the frozen VAE keeps"):
        assert heading in markdown
    assert set(report["input_reliance"]["ratio"]) == {"state", "instruction", "frames"}
    assert "| instruction | " in markdown
    assert "| 1 | 37.04 % | 14.29 % | 0.00 % |" in markdown and "(composition.png)" in markdown


def test_analyze_takes_a_config_file_then_overrides_then_flags(runs, tmp_path, capsys):
    config = tmp_path / "analyze.toml"
    config.write_text(f'dataset = "{runs["dataset"]}"\nwindows_per_task = 2\nseed = 3\nfigures = false\n'
                      'skill_families = "task-0=pick,task-1=push"\nthreads = 1\n')
    out = tmp_path / "analysis"
    assert main(["analyze", str(runs["full"]), "--config", str(config), "windows_per_task=3", "seed=4",
                 "--seed", "5", "--out", str(out)]) == 0
    report = _strict_json(out / "analysis.json")
    assert report["dataset"]["model_windows"] == 6 and report["dataset"]["seed"] == 5  # override, then flag
    assert sorted(report["files"]) == ["analysis.json", "analysis.md"]  # figures = false, from the file
    capsys.readouterr()
    assert main(["analyze", str(runs["full"]), "--config", str(config), "figures=maybe"]) == 2
    assert "figures: expected true/false, got 'maybe'" in capsys.readouterr().err


def test_without_mt_or_skill_families_the_report_says_why(runs, tmp_path):
    report = run_analyses(runs["-MT"], out=tmp_path, windows_per_task=2, figures=False)
    assert "trained without the MT loss" in report["composition"]["skipped"]
    assert "no skill family for task 'task-0'" in report["similarity"]["skipped"]
    assert report["retrieval"]["ids_used"] > 0
    markdown = (tmp_path / "analysis.md").read_text()
    assert "*Skipped:* " in markdown and "![" not in markdown and not list(tmp_path.glob("*.png"))
    assert _strict_json(tmp_path / "analysis.json")["files"] == ["analysis.json", "analysis.md"]
    with pytest.raises(ValueError, match="top_ids must be a positive int, got 0"):
        run_analyses(runs["-MT"], out=tmp_path, top_ids=0)


def test_parse_families():
    assert parse_families(None) is None
    with pytest.raises(ValueError, match="'task-0' must look like TASK=FAMILY"):
        parse_families("task-0")
