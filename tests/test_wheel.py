"""The wheel is the package: built from the source, installed into a fresh venv, it runs from anywhere.

The dependencies come from the running interpreter's site-packages through a ``.pth`` file of plain
paths; the checkout's own (editable) install there is an import hook that such paths do not run, and
the test checks that ``aed_rl`` is imported from the fresh venv, never from the checkout.
"""
import os
import shutil
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from tests.tiny_runs import TINY_OVERRIDES

REPO = Path(__file__).parents[1]
#: The shipped demo_cpu config at the tests' tiny size (its own model sizes dropped), two steps.
TINY = ["model={}", *TINY_OVERRIDES, "optim.steps=2"]


def _run(*command, cwd: Path, env: dict) -> str:
    done = subprocess.run([str(c) for c in command], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{command}: exit {done.returncode}\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.mark.slow
def test_the_wheel_installs_into_a_fresh_venv_and_runs_outside_the_checkout(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["OMP_NUM_THREADS"] = "1"
    source = tmp_path / "source"  # build a copy: an in-tree build would leave build/ and *.egg-info behind
    shutil.copytree(REPO / "aed_rl", source / "aed_rl", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    wheels = tmp_path / "wheels"
    _run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", wheels, source,
         cwd=tmp_path, env=env)
    (wheel,) = wheels.glob("aed_rl-*.whl")

    venv = tmp_path / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp_path, env=env)
    python, script = venv / "bin" / "python", venv / "bin" / "aed-rl"
    _run(sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", wheel, cwd=tmp_path, env=env)
    venv_site = Path(_run(python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))",
                          cwd=tmp_path, env=env).strip())
    dependencies = [*site.getsitepackages(), sysconfig.get_path("purelib")]
    (venv_site / "dependencies.pth").write_text("".join(f"{p}\n" for p in dict.fromkeys(dependencies)))

    work = tmp_path / "work"  # outside the checkout
    work.mkdir()
    where = _run(python, "-c", "import aed_rl; print(aed_rl.__file__)", cwd=work, env=env).strip()
    assert Path(where).is_relative_to(venv), f"aed_rl imported from {where}, not from the fresh venv"

    assert _run(script, "--version", cwd=work, env=env).strip() == "aed-rl 0.1.0"
    _run(python, "-c", "from aed_rl.data import write_synthetic_dataset; write_synthetic_dataset('ds', "
                       "lengths=(30, 25))", cwd=work, env=env)
    out = _run(script, "train", "--config", "demo_cpu", "dataset=ds", "run_dir=run", *TINY, cwd=work, env=env)
    assert "trained 2 steps" in out and (work / "run" / "checkpoint.pt").is_file()
    _run(python, "-c", "from aed_rl.trainers import TrainConfig, load_config; "  # the shipped profiles too
                       "assert load_config(TrainConfig, None, ['profile=reference']).loss.time_weighting",
         cwd=work, env=env)
    out = _run(script, "experiment", "ablation", "--report", "--no-progress", "--out", "experiments",
               cwd=work, env=env)
    assert "| Full |" in out and (work / "experiments" / "ablation" / "results.md").is_file()
