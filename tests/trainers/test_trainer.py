import pytest
import torch
from tensordict import TensorDict

from aed_rl import keys
from aed_rl.trainers import CHECKPOINT_NAME, OptimConfig, load_checkpoint, load_policy, train
from aed_rl.trainers.deployment import DEPLOYMENT_KEYS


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
