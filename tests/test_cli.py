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
