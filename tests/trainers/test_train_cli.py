import logging
from pathlib import Path

from aed_rl import demo
from aed_rl.cli import main
from aed_rl.data import write_synthetic_dataset
from aed_rl.trainers import load_checkpoint, save_checkpoint
from tests.tiny_runs import TINY_OVERRIDES

CONFIGS = Path(__file__).parents[2] / "aed_rl" / "configs"


def test_train_command_runs_and_resumes(tmp_path, capsys):
    write_synthetic_dataset(tmp_path / "ds", lengths=(30, 25, 40, 20))
    args = ["train", "--config", str(CONFIGS / "tiny.toml"), f"dataset={tmp_path / 'ds'}",
            f"run_dir={tmp_path / 'run'}", "optim.steps=3", "progress=false", "vae.steps=2"]
    assert main(args) == 0
    assert "trained 3 steps" in capsys.readouterr().out
    assert main(args[:3] + ["--resume"] + args[3:-2] + ["optim.steps=4", "progress=false", "vae.steps=2"]) == 0
    assert "trained 4 steps" in capsys.readouterr().out


def test_train_command_names_bad_input_without_a_traceback(tmp_path, capsys):
    write_synthetic_dataset(tmp_path / "ds", lengths=(30, 25))
    base = ["train", "--config", str(CONFIGS / "tiny.toml"), f"run_dir={tmp_path / 'run'}", "progress=false"]
    cases = [
        ([f"dataset={tmp_path / 'ds'}", "model.layerz=2"], "unknown key(s) ['layerz']"),
        ([f"dataset={tmp_path / 'missing'}"], str(tmp_path / "missing")),
        ([f"dataset={tmp_path / 'ds'}", "--resume"], "nothing to resume"),
    ]
    for extra, message in cases:
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.startswith("aed-rl train: ") and message in err and "Traceback" not in err
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")  # a run a plain `train` would overwrite
    assert main(base + [f"dataset={tmp_path / 'ds'}"]) == 2
    assert "exists: pass resume=True (--resume)" in capsys.readouterr().err


TINY = [*TINY_OVERRIDES, "model={}", "vae.steps=2", "vae.batch_size=4", "optim.steps=2", "optim.batch_size=2"]


def test_demo_trains_and_then_reuses_its_cached_run(tmp_path, monkeypatch, caplog):
    # the demo's train part on a tiny synthetic dataset (collection and evaluation have their own tests)
    monkeypatch.setattr(demo, "_collect", lambda settings, workdir: write_synthetic_dataset(
        workdir / "data", lengths=(30, 25)).path if not (workdir / "data").exists() else workdir / "data")
    first = demo.run_demo(tmp_path, quick=True, overrides=TINY, evaluate_policy=False)
    assert Path(first["checkpoint"]).is_file() and set(first["timings"]) == {"collect", "train (stages + world model)"}
    with caplog.at_level(logging.INFO, logger="aed_rl"):
        second = demo.run_demo(tmp_path, quick=True, overrides=TINY, evaluate_policy=False)
    assert second["checkpoint"] == first["checkpoint"]
    assert f"{first['checkpoint']} is trained (2 steps): reused" in caplog.messages
    assert "== train (stages + world model)" in caplog.messages  # the stage lines a user reads


def test_bad_stage_settings_and_corrupt_checkpoints_are_refused_before_any_stage_runs(tmp_path, capsys):
    write_synthetic_dataset(tmp_path / "ds", lengths=(30, 25))
    base = ["train", "--config", str(CONFIGS / "tiny.toml"), f"dataset={tmp_path / 'ds'}",
            f"run_dir={tmp_path / 'run'}", "progress=false", "vae.steps=2", "optim.steps=2"]
    for bad, message in [("vae.stages=5", "vae.stages=5: the dataset's 16 px frames are not a multiple of 2**5"),
                         ("features.target_stages=5", "features.target_stages=5: the dataset's 16 px frames"),
                         ("optim.batch_size=100000", "optim.batch_size=100000 exceeds the 55 training windows"),
                         ("vae.batch_size=100000", "vae.batch_size=100000 exceeds the 55 frames")]:
        assert main(base + [bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("aed-rl train: ") and message in err and err.count("\n") == 1
        assert not (tmp_path / "ds" / "cache").exists()  # refused before the first stage

    assert main(base) == 0
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    good = load_checkpoint(checkpoint)
    corrupt = {
        "random bytes": lambda: checkpoint.write_bytes(bytes(range(256)) * 8),
        "no optimiser state": lambda: save_checkpoint(checkpoint, **_without(good, "optimizer")),
        "other weight shapes": lambda: save_checkpoint(checkpoint, **{**_without(good), "model": {
            name: value[..., :1] for name, value in good["model"].items()}}),
    }
    messages = {"random bytes": "is not a loadable aed_rl checkpoint", "no optimiser state": "lacks ['optimizer']",
                "other weight shapes": "does not fit this run's model"}
    for name, write in corrupt.items():
        write()
        assert main(base + ["--resume"]) == 2, name
        err = capsys.readouterr().err
        assert err.startswith(f"aed-rl train: resume: {checkpoint}") and messages[name] in err, err
        assert err.count("\n") == 1 and "Traceback" not in err


def _without(state: dict, *names: str) -> dict:
    """``state``'s entries as ``save_checkpoint`` keywords, less ``names``."""
    return {k: v for k, v in state.items() if k not in ("format", "format_version", *names)}
