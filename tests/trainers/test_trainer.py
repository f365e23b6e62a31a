import os
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from aed_rl import keys
from aed_rl.cli import main
from aed_rl.files import DirectoryBusy, exclusive_directory
from aed_rl.trainers import CHECKPOINT_NAME, NonFiniteLoss, OptimConfig, load_checkpoint, load_policy, train
from aed_rl.trainers import make_window_sampler, prepare_stages, trainer
from aed_rl.trainers.deployment import DEPLOYMENT_KEYS
from aed_rl.trainers.training_buffer import state_normalizer


def _obs(batch=2):
    return TensorDict({keys.IMAGE_KEY: torch.randint(0, 256, (batch, 3, 16, 32), dtype=torch.uint8),
                       keys.STATE_KEY: torch.randn(batch, 7),
                       keys.INSTRUCTION_KEY: ["Do task 0.", "Do task 1."][:batch]}, [batch])


def test_end_to_end_checkpoint_holds_everything_to_resume_and_deploy(tmp_path, tiny_dataset, tiny_config):
    cfg = tiny_config()
    result = train(cfg)
    assert result.steps == 6 and len(result.losses) == 6
    assert all(torch.isfinite(torch.tensor(result.losses)))
    state = load_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)
    for key in ("model", "optimizer", "scheduler", "rng", "config", "deployment", "fingerprints"):
        assert key in state
    assert set(DEPLOYMENT_KEYS) <= set(state["deployment"])
    assert state["config"]["preset"] == "tiny" and state["deployment"]["image_size"] == 16
    assert state["config"]["policy"] == state["deployment"]["policy"] == "aed"  # the default kind
    assert (tmp_path / "run" / "loss_curve.png").stat().st_size > 0
    assert (tmp_path / "run" / "train" / "scalars" / "loss.csv").read_text().count("\n") == 3

    policy = load_policy(result.checkpoint, steps=2)
    assert policy.kind == "aed"
    action = policy(_obs())["action"]
    assert action.shape == (2, 4) and torch.isfinite(action).all()
    low, high = tiny_dataset.normalizer.minimum, tiny_dataset.normalizer.maximum
    assert ((action >= low - 1e-5) & (action <= high + 1e-5)).all()


def test_training_without_mt_and_with_bf16_autocast(tmp_path, tiny_dataset, tiny_config):
    cfg = tiny_config(ablation="-MT", optim=OptimConfig(steps=2, batch_size=4, bf16=True))
    result = train(cfg)
    assert len(result.losses) == 2 and all(torch.isfinite(torch.tensor(result.losses)))
    assert load_policy(result.checkpoint).model.transition_predictor is None


def test_an_existing_run_is_not_overwritten_without_resume(tmp_path, tiny_dataset, tiny_config):
    cfg = tiny_config(optim=OptimConfig(steps=1, batch_size=2))
    train(cfg)
    try:
        train(cfg)
    except ValueError as err:
        assert "resume" in str(err)
    else:
        raise AssertionError("a second run into the same run_dir must be refused")


@pytest.mark.render
def test_the_loaded_policy_rolls_out_in_a_meta_world_env(tmp_path, tiny_dataset, tiny_config):
    from torchrl.envs import InitTracker, TransformedEnv

    from aed_rl.collectors import make_env

    checkpoint = train(tiny_config(optim=OptimConfig(steps=1, batch_size=2))).checkpoint
    policy = load_policy(checkpoint, steps=2)
    env = TransformedEnv(make_env("reach-v3", image_size=policy.image_size, max_steps=6), InitTracker())
    try:
        rollout = env.rollout(6, policy)
    finally:
        env.close()
    assert rollout.shape == (6,) and torch.isfinite(rollout["action"]).all()
    assert rollout[keys.PLAN_STEP_KEY].tolist() == [0, 1, 2, 3, 0, 1]  # tiny preset: replan every 4 actions


def test_a_second_writer_into_a_locked_run_dir_is_refused(tmp_path, tiny_dataset, tiny_config, capsys):
    cfg = tiny_config(optim=OptimConfig(steps=1, batch_size=2))
    with exclusive_directory(cfg.run_dir, "aed-rl train"):  # a run in progress in this directory
        with pytest.raises(DirectoryBusy, match=f"{cfg.run_dir} is in use by another aed-rl train"):
            train(cfg)
        assert main(["train", f"dataset={cfg.dataset}", f"run_dir={cfg.run_dir}", "preset=tiny"]) == 2
        assert "in use by another aed-rl train" in capsys.readouterr().err
    assert not (Path(cfg.run_dir) / CHECKPOINT_NAME).exists() and not (Path(cfg.run_dir) / "train").exists()
    train(cfg)  # the lock died with its holder
    assert load_checkpoint(Path(cfg.run_dir) / CHECKPOINT_NAME)["step"] == 1


def test_training_stops_at_the_first_non_finite_loss_and_keeps_the_last_good_checkpoint(
        tmp_path, tiny_dataset, tiny_config, monkeypatch, capsys):
    cfg = tiny_config(checkpoint_every=2)  # checkpoints after steps 2 and 4 of 6
    original, calls = TensorDictReplayBuffer.sample, []

    def nan_from_step_3(self, *args, **kwargs):  # a NaN in the proprio of every window from step 3 on
        batch = original(self, *args, **kwargs)
        calls.append(1)
        if len(calls) >= 3:
            batch.set(keys.STATE_KEY, torch.full_like(batch.get(keys.STATE_KEY), float("nan")))
        return batch

    monkeypatch.setattr(TensorDictReplayBuffer, "sample", nan_from_step_3)
    with pytest.raises(NonFiniteLoss, match=r"step 3: non-finite loss=nan, loss_action_fm=nan") as err:
        train(cfg)
    assert "step 2" in str(err.value) and "\n" not in str(err.value)
    state = load_checkpoint(Path(cfg.run_dir) / CHECKPOINT_NAME)
    assert state["step"] == 2 and all(torch.isfinite(v).all() for v in state["model"].values())

    calls.clear()
    assert main(["train", f"dataset={cfg.dataset}", f"run_dir={tmp_path / 'cli'}", "--config",
                 str(Path(__file__).parents[2] / "aed_rl" / "configs" / "tiny.toml"), "progress=false", "vae.steps=2",
                 "optim.steps=4"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("aed-rl train: step 3: non-finite loss=nan") and err.count("\n") == 1
    assert not (tmp_path / "cli" / CHECKPOINT_NAME).exists()  # no checkpoint of the NaN weights


def test_a_batch_larger_than_the_memory_available_is_refused_before_it_is_drawn(
        tmp_path, tiny_dataset, tiny_config, monkeypatch):
    cfg = tiny_config(optim=OptimConfig(steps=1, batch_size=50))
    prepared = prepare_stages(tiny_dataset, cfg)
    window = make_window_sampler(tiny_dataset, cfg, prepared, state_normalizer(tiny_dataset))(torch.tensor([7]))
    needed = 50 * window.bytes()  # the windows' latents, MT targets, token ids, actions, ...
    assert 0 < trainer._available_memory() <= os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    monkeypatch.setattr(trainer, "_available_memory", lambda: needed - 1)  # a machine one byte short
    with pytest.raises(ValueError, match=rf"optim.batch_size=50: its windows alone need {needed / 1e9:.3g} GB"):
        train(cfg)
    assert not (tmp_path / "run" / CHECKPOINT_NAME).exists()
    monkeypatch.setattr(trainer, "_available_memory", lambda: needed)
    assert train(cfg).steps == 1
