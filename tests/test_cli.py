import subprocess
import sys

from aed_rl.cli import main


def test_info_prints_versions_and_presets(capsys):
    assert main(["info", "--no-gl"]) == 0
    out = capsys.readouterr().out
    assert "torchrl 0.14" in out and "preset paper" in out and "d_a=1024" in out


def test_console_entry_point_runs_as_a_module():
    out = subprocess.run([sys.executable, "-m", "aed_rl.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "info" in out.stdout


def test_eval_loads_the_policy_and_prints_the_table(tmp_path, monkeypatch, capsys):
    import aed_rl.trainers
    from tests.collectors.test_evaluation import _make_tiny_policy

    def load_policy(path):
        assert path == str(tmp_path / "ckpt.pt")
        policy = _make_tiny_policy()
        policy.tasks = ["reach-v3"]
        return policy

    monkeypatch.setattr(aed_rl.trainers, "load_policy", load_policy, raising=False)
    code = main(["eval", str(tmp_path / "ckpt.pt"), "--episodes", "1", "--max-steps", "5", "--videos", "1",
                 "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    assert "| reach-v3 | 0 % |" in out and "**mean**" in out
    assert (tmp_path / "eval" / "results.json").is_file() and len(list((tmp_path / "eval" / "videos").iterdir())) == 1
