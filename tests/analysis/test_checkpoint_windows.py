import pytest
import torch

from aed_rl import keys
from aed_rl.analysis.checkpoint_windows import load_checkpoint_windows
from aed_rl.data import DemonstrationDataset, write_synthetic_dataset
from aed_rl.trainers import CheckpointError, TokenizerConfig, load_checkpoint, prepare_stages, save_checkpoint


def test_windows_are_the_trainers_with_the_training_ids_and_features(runs):
    windows = load_checkpoint_windows(runs["full"])
    assert windows.tasks == ["task-0", "task-1"] and windows.trained_with_mt and windows.step == 3
    trained = prepare_stages(DemonstrationDataset(runs["dataset"]), windows.config)  # the run's cached stages
    assert torch.equal(windows.prepared.token_ids, trained.token_ids)
    assert torch.equal(windows.prepared.token_mask, trained.token_mask)
    torch.testing.assert_close(windows.prepared.latents, trained.latents)
    torch.testing.assert_close(windows.prepared.targets, trained.targets)
    rows = windows.select_rows(5, seed=1)
    batch = next(windows.windows(rows, batch_size=len(rows)))
    assert torch.equal(batch[keys.TOKEN_IDS_KEY], trained.token_ids[rows])
    assert batch[keys.TRANSITION_FEATURES_KEY].shape[:2] == (len(rows), windows.config.model_config().intervals + 1)


@pytest.mark.parametrize("changes", [dict(tokenizer=TokenizerConfig(aggregation="tok_agg")),
                                     dict(model={"action_encoding": "mlp"})], ids=["tok_agg", "mlp"])
def test_an_aggregation_ablation_gets_the_history_input_it_trained_on(runs, tmp_path, train_run, changes):
    windows = load_checkpoint_windows(train_run(tmp_path, runs["dataset"], **changes))
    trained = prepare_stages(DemonstrationDataset(runs["dataset"]), windows.config)
    rows = windows.select_rows(3)
    batch = next(windows.windows(rows, batch_size=len(rows)))
    for key, value in trained.history_features().items():
        assert torch.equal(batch[key], value[rows]), key
    assert windows.model.prefix_stages(batch)["e_v"].shape[:2] == (len(rows), windows.config.model_config().intervals)


def test_select_rows_draws_full_history_windows_per_task(runs):
    windows = load_checkpoint_windows(runs["full"])
    history = windows.config.model_config().history
    rows = windows.select_rows(7, seed=3)
    assert torch.equal(rows, windows.select_rows(7, seed=3)) and torch.equal(rows, rows.sort().values)
    assert torch.bincount(windows.task_ids[rows]).tolist() == [7, 7]
    assert (windows.dataset.steps.get(keys.STEP_KEY)[rows] >= history).all()
    assert len(windows.select_rows(10_000)) == len(windows.full_history_rows())
    with pytest.raises(ValueError, match="per_task must be >= 1"):
        windows.select_rows(0)


def test_another_dataset_is_normalised_with_the_checkpoints_statistics(runs, tmp_path):
    other = write_synthetic_dataset(tmp_path / "other", lengths=(20, 20), seed=5)
    windows = load_checkpoint_windows(runs["full"], other.path)
    deploy = load_checkpoint(runs["full"])["deployment"]
    torch.testing.assert_close(windows.dataset.normalizer.minimum, deploy["action_min"])
    assert not torch.equal(other.normalizer.minimum, deploy["action_min"])
    assert len(windows.prepared.token_ids) == len(other)


def test_bad_inputs_name_the_file_and_what_was_expected(runs, tmp_path):
    wide = write_synthetic_dataset(tmp_path / "wide", lengths=(12,), action_dim=5)
    with pytest.raises(ValueError, match=r"wide/manifest.json: action_dim is 5, but checkpoint .* trained on 4"):
        load_checkpoint_windows(runs["full"], wide.path)
    with pytest.raises(FileNotFoundError, match="dataset .*nowhere not found"):
        load_checkpoint_windows(runs["full"], tmp_path / "nowhere")
    bare = save_checkpoint(tmp_path / "bare.pt", step=1, model={})
    with pytest.raises(CheckpointError, match="no 'config' entry"):
        load_checkpoint_windows(bare)
