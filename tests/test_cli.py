import hashlib
import json
import logging
import subprocess
import sys

import pytest

import aed_rl
from aed_rl.cli import COMMANDS, info, main
from aed_rl.cli.train import train_config_keys


def test_info_prints_versions_and_presets(capsys):
    assert main(["info", "--no-gl"]) == 0
    out = capsys.readouterr().out
    assert "torchrl 0.14" in out and "preset paper" in out and "d_a=1024" in out


@pytest.fixture
def library_logger():
    """The ``aed_rl`` logger, its level and handlers put back as they were after the test."""
    logger = logging.getLogger("aed_rl")
    level, handlers = logger.level, list(logger.handlers)
    yield logger
    logger.setLevel(level)
    logger.handlers[:] = handlers


@pytest.mark.parametrize("flags, shown", [((), ["info", "warning"]), (("-v",), ["debug", "info", "warning"]),
                                          (("--quiet",), ["warning"])])
def test_the_librarys_notes_go_to_stderr_at_the_level_of_v_and_q(capsys, monkeypatch, library_logger, flags, shown):
    def notes(args):
        for level in ("debug", "info", "warning"):
            getattr(logging.getLogger("aed_rl.demo"), level)(f"a {level} note")
        print("the result")
        return 0

    monkeypatch.setattr(info, "run", notes)
    assert main([*flags, "info"]) == 0
    out, err = capsys.readouterr()
    assert out == "the result\n" and err == "".join(f"a {level} note\n" for level in shown)
    assert main(["info"]) == 0 and len(capsys.readouterr().err.splitlines()) == 2  # set up again, not twice


def test_v_and_q_go_before_the_sub_command_and_exclude_each_other(capsys):
    with pytest.raises(SystemExit):
        main(["-v", "-q", "info"])
    assert "not allowed with argument" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["info", "-q"])


def test_console_entry_point_runs_as_a_module():
    out = subprocess.run([sys.executable, "-m", "aed_rl.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "info" in out.stdout


def test_help_gives_each_sub_command_its_docstrings_first_line_and_version_prints_the_version(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
    for name, command in COMMANDS.items():
        summary = command.__doc__.strip().splitlines()[0]
        assert f"{name} {summary}" in out
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out == f"aed-rl {aed_rl.__version__}\n"


def test_train_help_lists_every_config_key_with_its_doc(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    lines = capsys.readouterr().out.splitlines()
    keys = train_config_keys()
    assert all(key.doc for key in keys), [key.name for key in keys if not key.doc]
    for key in keys:
        assert any(line.startswith(f"  {key.name}={key.default}") for line in lines), key.name
    names = [key.name for key in keys]
    assert {"dataset", "optim.lr", "loss.tau_shift", "vae.width", "model.model_dim", "model.prefix"} <= set(names)
    assert "model" not in names  # expanded into the ModelConfig sizes and the switches
    (lr,) = [line for line in lines if line.startswith("  optim.lr=")]
    assert lr.split() == ["optim.lr=0.0001", "AdamW."]  # OptimConfig's "lr, betas, weight_decay: AdamW."
    (prefix,) = [line for line in lines if line.startswith("  model.prefix=")]
    assert "aed" in prefix and "none" in prefix


@pytest.mark.parametrize("config, message", [
    ("nope", "unknown config 'nope'; available: ['demo_cpu', 'mt10_cpu', 'tiny']"),
    ("DIR/none.toml", "config file DIR/none.toml not found"),
])
def test_train_finds_shipped_configs_by_name_and_others_by_path(tmp_path, capsys, config, message):
    config = config.replace("DIR", str(tmp_path))
    assert main(["train", "--config", config]) == 2
    assert capsys.readouterr().err.startswith(f"aed-rl train: {message.replace('DIR', str(tmp_path))}")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A checkpoint trained for one step on a Meta-World-shaped dataset (4-D actions, 7-D state, 16 px)."""
    from aed_rl.data import write_synthetic_dataset
    from aed_rl.trainers import train
    from tests.tiny_runs import make_tiny_config

    root = tmp_path_factory.mktemp("trained")
    write_synthetic_dataset(root / "ds", lengths=(30, 25))
    return train(make_tiny_config(root, "vae.steps=1", "vae.batch_size=4", "optim.steps=1",
                                  "optim.batch_size=2")).checkpoint


def test_eval_of_a_trained_checkpoint_prints_the_table(checkpoint, tmp_path, capsys, monkeypatch):
    import torch

    reads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda f, *a, **kw: reads.append(f) or real_load(f, *a, **kw))
    code = main(["eval", str(checkpoint), "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "5",
                 "--videos", "1", "--no-progress"])
    assert code == 0
    assert reads.count(checkpoint) == 1  # the policy, its settings and the tracker's step from one read
    monkeypatch.undo()
    out = capsys.readouterr().out
    assert "| reach-v3 | 0 % |" in out and "**mean**" in out
    results = checkpoint.parent / "eval"
    assert (results / "results.json").is_file() and len(videos := list((results / "videos").iterdir())) == 1
    logged = checkpoint.parent / "train" / "videos" / f"eval_video_{videos[0].stem}_1{videos[0].suffix}"  # step 1
    assert logged.read_bytes() == videos[0].read_bytes()  # and to the run's (CSV) tracker

    # replanning every action with one Euler step: recorded with the results
    replan = tmp_path / "replan"
    assert main(["eval", str(checkpoint), "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "3",
                 "--execute-steps", "1", "--euler-steps", "1", "--out", str(replan), "--no-progress"]) == 0
    settings = json.loads((replan / "results.json").read_text())["settings"]
    digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert settings["policy_settings"] == {"execute_steps": 1, "steps": 1, "checkpoint_sha256": digest}
    assert main(["eval", str(checkpoint), "--execute-steps", "99", "--no-progress"]) == 2
    assert "execute_steps=99 must lie in [1, horizon=" in capsys.readouterr().err


def test_eval_takes_its_training_configs_eval_table_then_a_config_file_then_overrides_then_flags(tmp_path, capsys):
    from aed_rl.data import write_synthetic_dataset
    from aed_rl.trainers import train
    from tests.tiny_runs import make_tiny_config

    write_synthetic_dataset(tmp_path / "ds", lengths=(30, 25))
    trained = train(make_tiny_config(tmp_path, "vae.steps=1", "vae.batch_size=4", "optim.steps=1", "optim.batch_size=2",
                                     'eval.tasks=["reach-v3"]', "eval.episodes=2", "eval.max_steps=3", "eval.envs=1",
                                     "eval.seed=7")).checkpoint

    def settings(out):
        return json.loads((tmp_path / out / "results.json").read_text())["settings"]

    assert main(["eval", str(trained), "--out", str(tmp_path / "table"), "--no-progress"]) == 0
    table = settings("table")
    assert (table["tasks"], table["episodes_per_task"], table["seed"], table["max_steps"], table["envs"]) == (
        ["reach-v3"], 2, 7, 3, 1)
    (tmp_path / "eval.toml").write_text('episodes = 1\nseed = 5\ntasks = ["reach-v3"]\nenvs = 2\n')
    assert main(["eval", str(trained), "--config", str(tmp_path / "eval.toml"), "max_steps=2", "seed=6",
                 "--episodes", "3", "--out", str(tmp_path / "mixed"), "--no-progress"]) == 0
    mixed = settings("mixed")
    assert (mixed["episodes_per_task"], mixed["seed"], mixed["max_steps"], mixed["envs"]) == (3, 6, 2, 2)
    capsys.readouterr()
    (tmp_path / "bad.toml").write_text("episode = 1\n")
    for argv, message in ((["--config", str(tmp_path / "bad.toml")], "unknown key(s) ['episode']"),
                          (["episodes=0"], "EvalConfig: episodes must be"), (["episodes=ten"], "expected an integer"),
                          (["--config", str(tmp_path / "none.toml")], "none.toml not found")):
        assert main(["eval", str(trained), *argv, "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("aed-rl eval: ") and message in err and err.count("\n") == 1


def test_eval_without_tasks_uses_the_checkpoints_and_refuses_unknown_ones(tmp_path, capsys, monkeypatch):
    import aed_rl.trainers

    class Policy:
        tasks, image_size = ["task-0"], 16  # a synthetic dataset's task: no env of that name

    monkeypatch.setattr(aed_rl.trainers, "load_policy", lambda path, state=None: Policy())
    monkeypatch.setattr(aed_rl.trainers, "load_checkpoint", lambda path: {"config": {}})  # no [eval] table
    (tmp_path / "ckpt.pt").write_bytes(b"")  # hashed to tell checkpoints apart
    assert main(["eval", str(tmp_path / "ckpt.pt"), "--no-progress"]) == 2
    assert "unknown task 'task-0'" in capsys.readouterr().err


def test_eval_resume_finishes_an_interrupted_evaluation_of_the_same_checkpoint_only(checkpoint, tmp_path, capsys):
    import torch

    out = tmp_path / "eval"
    args = ["eval", str(checkpoint), "--tasks", "reach-v3", "--episodes", "3", "--max-steps", "3", "--no-progress",
            "--out", str(out)]
    assert main(args) == 0
    whole = json.loads((out / "results.json").read_text())["records"]
    log = out / "episodes.jsonl"
    log.write_text("".join(log.read_text().splitlines(keepends=True)[:2]))  # killed after its first episode
    capsys.readouterr()

    assert main(args) == 2  # a rerun without --resume would lose the finished episode: refused
    assert capsys.readouterr().err == (f"aed-rl eval: {log} holds 1 episodes of an earlier evaluation: resume it "
                                       "(--resume, resume=True) or evaluate into another out dir (--out)\n")
    assert main(args + ["--resume"]) == 0
    assert json.loads((out / "results.json").read_text())["records"] == whole
    assert len(log.read_text().splitlines()) == 1 + 3

    state = torch.load(checkpoint, weights_only=True)
    state["step"] += 1  # another checkpoint: loads the same, hashes otherwise
    torch.save(state, tmp_path / "other.pt")
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "other.pt")] + args[2:] + ["--resume"]) == 2
    assert "logged under other settings (policy_settings differ)" in capsys.readouterr().err


def test_eval_reuse_takes_the_episodes_of_a_longer_evaluation_of_the_same_checkpoint_only(checkpoint, tmp_path,
                                                                                             caplog):
    import torch

    args = ["--tasks", "reach-v3", "--max-steps", "3", "--envs", "1", "--no-progress"]
    assert main(["eval", str(checkpoint), *args, "--episodes", "3", "--out", str(tmp_path / "long")]) == 0
    whole = json.loads((tmp_path / "long" / "results.json").read_text())["records"]
    with caplog.at_level("INFO", logger="aed_rl.collectors.evaluation"):
        assert main(["eval", str(checkpoint), *args, "--episodes", "2", "--out", str(tmp_path / "short"),
                     "--reuse", str(tmp_path / "long")]) == 0
    assert f"2 episodes taken from {tmp_path / 'long' / 'episodes.jsonl'}" in caplog.text
    assert json.loads((tmp_path / "short" / "results.json").read_text())["records"] == whole[:2]

    state = torch.load(checkpoint, weights_only=True)
    state["step"] += 1  # another checkpoint (the same weights, another hash): its evaluation runs its own episodes
    torch.save(state, tmp_path / "other.pt")
    caplog.clear()
    with caplog.at_level("INFO", logger="aed_rl.collectors.evaluation"):
        assert main(["eval", str(tmp_path / "other.pt"), *args, "--episodes", "2", "--out", str(tmp_path / "other"),
                     "--reuse", str(tmp_path / "long")]) == 0
    assert "taken from" not in caplog.text


@pytest.mark.parametrize("flag, value, least", [
    ("--threads", "0", 1), ("--episodes", "0", 1), ("--max-steps", "0", 1), ("--videos", "-1", 0),
    ("--workers", "0", 1), ("--seed", "-1", 0), ("--task-set-seed", "-1", 0), ("--euler-steps", "0", 1),
    ("--execute-steps", "0", 1), ("--episodes", "ten", 1), ("--envs", "0", 1),
])
def test_eval_refuses_out_of_range_flags_naming_them(tmp_path, capsys, flag, value, least):
    with pytest.raises(SystemExit) as exit_:
        main(["eval", str(tmp_path / "ckpt.pt"), flag, value])
    assert exit_.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]  # argparse: the usage, then this line
    assert last == f"aed-rl eval: error: argument {flag}: expected an int >= {least}, got {value!r}"


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "point_mass-easy"], "trained with action size 4, but the env of 'point_mass-easy' has 2"),
    (["--out", "FILE"], "is a file; aed-rl eval expected a directory"),
    (["--tasks", ""], "no task given"),
])
def test_eval_refuses_bad_arguments_in_one_line(checkpoint, tmp_path, capsys, argv, message):
    (tmp_path / "FILE").write_text("")
    argv = [str(tmp_path / "FILE") if a == "FILE" else a for a in argv]
    defaults = ["--tasks", "reach-v3", "--out", str(tmp_path / "eval")]
    assert main(["eval", str(checkpoint), *defaults, *argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("aed-rl eval: ") and message in err and err.count("\n") == 1
    assert not (tmp_path / "eval" / "results.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--out", "FILE"], "is a file; aed-rl collect expected a directory"),
    (["--seed", "-1"], "seed must be an int >= 0, got -1"),
    (["--action-noise", "inf"], "action_noise must be a finite float >= 0, got inf"),
    (["--image-size", "0"], "image_size must be an int >= 1, got 0"),
    (["--max-steps", "0"], "max_steps must be None or an int >= 1, got 0"),
    (["--post-success-steps", "-1"], "post_success_steps must be an int >= 0, got -1"),
    (["--episodes", "0"], "episodes_per_task must be an int >= 1, got 0"),
    (["--workers", "0"], "workers must be None or an int >= 1, got 0"),
    (["--tasks", "reach-v2"], "unknown task 'reach-v2'"),
])
def test_collect_refuses_bad_arguments_in_one_line(tmp_path, capsys, argv, message):
    (tmp_path / "FILE").write_text("")
    argv = [str(tmp_path / "FILE") if a == "FILE" else a for a in argv]
    assert main(["collect", "--tasks", "point_mass-easy", "--out", str(tmp_path / "ds"), *argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("aed-rl collect: ") and message in err and err.count("\n") == 1
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("argv, message", [
    (["--threads", "-1"], "--threads must be >= 0 (0: torch's default), got -1"),
    (["--out", "FILE"], "is a file; expected a directory"),
    (["--windows-per-task", "0"], "windows_per_task must be a positive int, got 0"),
])
def test_analyze_refuses_bad_arguments_in_one_line(checkpoint, tmp_path, capsys, argv, message):
    (tmp_path / "FILE").write_text("")
    argv = [str(tmp_path / "FILE") if a == "FILE" else a for a in argv]
    assert main(["analyze", str(checkpoint), "--no-figures", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("aed-rl analyze: ") and message in err and err.count("\n") == 1
