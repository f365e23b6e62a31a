import pytest
import torch

from aed_rl.trainers import CheckpointError, OptimConfig, load_checkpoint, load_policy, save_checkpoint, train


@pytest.fixture
def checkpoint(tmp_path, tiny_dataset, tiny_config):
    return train(tiny_config(optim=OptimConfig(steps=1, batch_size=2))).checkpoint


def test_a_truncated_checkpoint_is_refused(tmp_path, checkpoint):
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(checkpoint.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        load_policy(bad)


def test_a_foreign_checkpoint_is_refused(tmp_path):
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": torch.nn.Linear(2, 2).state_dict()}, foreign)
    with pytest.raises(CheckpointError, match="not an aed_rl checkpoint"):
        load_policy(foreign)
    bare = save_checkpoint(tmp_path / "bare.pt", step=0, model=torch.nn.Linear(2, 2).state_dict())
    with pytest.raises(CheckpointError, match="without deployment entries"):
        load_policy(bare)


def test_weights_that_do_not_fit_the_saved_sizes_are_refused(tmp_path, checkpoint):
    state = load_checkpoint(checkpoint)
    state["deployment"]["model_config"]["model_dim"] = 16
    state["deployment"]["model_config"]["head_dim"] = 8
    save_checkpoint(tmp_path / "mismatch.pt", **state)
    with pytest.raises(CheckpointError, match="does not rebuild"):
        load_policy(tmp_path / "mismatch.pt")


def test_a_checkpoint_from_before_the_baselines_loads_as_aed(tmp_path, checkpoint):
    state = load_checkpoint(checkpoint)
    del state["deployment"]["policy"], state["deployment"]["baseline"], state["config"]["policy"]
    save_checkpoint(tmp_path / "old.pt", **state)
    assert load_policy(tmp_path / "old.pt").kind == "aed"


def test_unseen_instructions_use_the_recorded_encoder(checkpoint):
    policy = load_policy(checkpoint)
    seen = policy.instruction_encoder(["Do task 0."])
    unseen = policy.instruction_encoder(["Open the door."])
    assert seen.shape == unseen.shape and not torch.equal(seen, unseen)
