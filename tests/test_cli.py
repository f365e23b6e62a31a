import json
import subprocess
import sys

import pytest

from aed_rl.cli import main


def test_info_prints_versions_and_presets(capsys):
    assert main(["info", "--no-gl"]) == 0
    out = capsys.readouterr().out
    assert "torchrl 0.14" in out and "preset paper" in out and "d_a=1024" in out


def test_console_entry_point_runs_as_a_module():
    out = subprocess.run([sys.executable, "-m", "aed_rl.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "info" in out.stdout


def test_eval_of_a_trained_checkpoint_prints_the_table(tmp_path, capsys):
    from aed_rl.data import write_synthetic_dataset
    from aed_rl.trainers import FeatureConfig, OptimConfig, TrainConfig, VAEConfig, train

    write_synthetic_dataset(tmp_path / "ds", lengths=(30, 25))  # Meta-World-shaped: 4-D actions, 7-D state, 16 px
    run = train(TrainConfig(
        dataset=str(tmp_path / "ds"), run_dir=str(tmp_path / "run"), preset="tiny",
        vae=VAEConfig(latent_channels=8, width=16, stages=2, steps=1, batch_size=4),
        features=FeatureConfig(target_dim=8, target_stages=2, text_dim=16),
        optim=OptimConfig(steps=1, batch_size=2), progress=False, threads=1,
    ))
    code = main(["eval", str(run.checkpoint), "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "5",
                 "--videos", "1", "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    assert "| reach-v3 | 0 % |" in out and "**mean**" in out
    results = run.checkpoint.parent / "eval"
    assert (results / "results.json").is_file() and len(list((results / "videos").iterdir())) == 1

    # replanning every action with one Euler step: recorded with the results
    replan = tmp_path / "replan"
    assert main(["eval", str(run.checkpoint), "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "3",
                 "--execute-steps", "1", "--euler-steps", "1", "--out", str(replan), "--no-progress"]) == 0
    settings = json.loads((replan / "results.json").read_text())["settings"]
    assert settings["policy_settings"] == {"execute_steps": 1, "steps": 1}
    assert main(["eval", str(run.checkpoint), "--execute-steps", "99", "--no-progress"]) == 2
    assert "execute_steps=99 must lie in [1, horizon=" in capsys.readouterr().err


def test_eval_without_tasks_uses_the_checkpoints_and_refuses_unknown_ones(tmp_path, capsys, monkeypatch):
    import aed_rl.trainers

    class Policy:
        tasks, image_size = ["task-0"], 16  # a synthetic dataset's task: no env of that name

    monkeypatch.setattr(aed_rl.trainers, "load_policy", lambda path: Policy())
    assert main(["eval", str(tmp_path / "ckpt.pt"), "--no-progress"]) == 2
    assert "unknown task 'task-0'" in capsys.readouterr().err
