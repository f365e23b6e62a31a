"""Smoke runs of the example scripts at tiny sizes (they import only aed_rl's public API)."""
import importlib.util
import math
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_custom_pipeline_trains(tmp_path):
    losses = _load("custom_pipeline").main(str(tmp_path), steps=2, batch_size=4)
    assert set(losses) == {"loss_action_fm", "loss_video_fm", "loss_transition"}
    assert all(math.isfinite(v) for v in losses.values())


@pytest.mark.render
def test_dm_control_reacher_collects_trains_and_evaluates(tmp_path):
    out = _load("dm_control_reacher").main(str(tmp_path), episodes=2, steps=2, batch_size=4, eval_episodes=1,
                                           max_steps=20, vae_steps=2)
    assert all(math.isfinite(v) for v in out["loss"].values()) and "loss_transition" in out["loss"]
    row = out["eval"]["tasks"]["reacher-easy"]
    assert row["episodes"] == 1 and row["failures"] == []
    assert (tmp_path / "eval" / "results.md").is_file() and any((tmp_path / "eval" / "videos").iterdir())


def test_vae_quality_scores_each_setting_and_caches_its_vae(tmp_path, capsys):
    from aed_rl.data import write_synthetic_dataset
    from aed_rl.experiments import load_experiment, plan_runs

    spec = tmp_path / "tiny_vae.toml"
    spec.write_text('config = "tiny"\nseeds = [0]\n'
                    '[data]\ntasks = ["reacher-easy"]\nepisodes_per_task = 2\nimage_size = 16\n'
                    '[variants]\nfull = []\n')
    run = plan_runs(load_experiment(spec), tmp_path / "out", progress=False)[0]
    write_synthetic_dataset(run.cfg.dataset, lengths=(12, 9), num_tasks=1)
    args = ["--experiment", str(spec), "--out", str(tmp_path / "out"), "--samples", "8",
            "vae.steps=1", "vae.steps=2,vae.width=8"]
    _load("experiments/vae_quality").main(args)
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| vae.")]
    assert [row.split(" | ")[0] for row in rows] == ["| vae.steps=1", "| vae.steps=2,vae.width=8"]
    assert (tmp_path / "out" / "vae_quality.png").is_file()
    assert len(list((tmp_path / "out").glob("data-*/cache/vae-*"))) == 2  # the runs' stage cache


@pytest.mark.render
@pytest.mark.slow
def test_frames_on_request_renders_half_the_frames_with_the_same_actions():
    out = _load("frames_on_request").main(steps=12, image_size=16)
    assert out["same actions"] and out["rendered every frame"] == 13
    assert out["rendered on request"] == 7  # t = 0, 2, ..., 12 (n = 4, k = 2)
    assert all(count < 13 for count in out["rendered per env (SerialEnv)"])
