"""``benchmarks/pausing.py``: a process tree is stopped for the block and continued after it, also when the
block fails, and the command line runs a command with the matching processes paused."""
import importlib
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")

# a parent that starts a child, both sleeping; the marker lets matching_processes find them
TREE = ("import subprocess, sys, time; marker = sys.argv[1]; "
        "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)', marker]); "
        "print(child.pid, flush=True); time.sleep(60)")


@pytest.fixture
def pausing(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    return importlib.import_module("pausing")


@pytest.fixture
def tree(tmp_path):
    marker = f"pausing-test-{tmp_path.name}"
    parent = subprocess.Popen([sys.executable, "-c", TREE, marker], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    yield marker, parent.pid, child
    subprocess.run(["kill", "-CONT", str(parent.pid), str(child)], check=False)
    subprocess.run(["kill", str(child)], check=False)
    parent.kill()
    parent.wait()


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def _wait_for_state(pid: int, wanted: str) -> str:
    for _ in range(100):
        if (state := _state(pid)) == wanted:
            break
        time.sleep(0.02)
    return state


def test_tree_is_stopped_in_the_block_and_continued_after_a_failure(pausing, tree):
    marker, parent, child = tree
    assert pausing.process_tree([parent]) == [parent, child]
    assert pausing.matching_processes(marker) == sorted([parent, child])
    with pytest.raises(RuntimeError, match="inside"):
        with pausing.paused([parent]) as stopped:
            assert stopped == [parent, child]
            assert _wait_for_state(parent, "T") == "T" and _wait_for_state(child, "T") == "T"
            raise RuntimeError("inside")
    assert _wait_for_state(parent, "S") == "S" and _wait_for_state(child, "S") == "S"


def test_command_line_runs_the_command_while_paused(pausing, tree, capsys):
    marker, parent, child = tree
    probe = f"import sys; sys.exit(0 if open('/proc/{child}/stat').read().rsplit(')', 1)[1].split()[0] == 'T' else 3)"
    assert pausing.main(["--pattern", marker, "--", sys.executable, "-c", probe]) == 0
    assert f"paused 2 processes: {' '.join(map(str, sorted([parent, child])))}" in capsys.readouterr().err
    assert _wait_for_state(child, "S") == "S"
    with pytest.raises(SystemExit):
        pausing.main(["--pattern", marker])  # no command
