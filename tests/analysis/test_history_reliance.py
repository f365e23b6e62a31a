import pytest
import torch

from aed_rl import keys as K
from aed_rl.analysis.checkpoint_windows import load_checkpoint_windows
from aed_rl.analysis.history_reliance import _chunk_error, _donors, history_reliance, input_reliance
from aed_rl.modules import FlowMatchingSampler


def test_donors_pick_another_window_of_the_asked_kind():
    tasks = torch.tensor([0, 0, 1, 1, 1, 2])
    g = torch.Generator().manual_seed(0)
    same, other = _donors(tasks, True, g), _donors(tasks, False, g)
    assert (tasks[same[:5]] == tasks[:5]).all() and (same[:5] != torch.arange(5)).all()
    assert same[5] == 5  # task 2 has no other window: itself
    assert (tasks[other] != tasks).all()


def test_chunk_error_leaves_padding_out():
    td = {K.ACTION_CHUNK_KEY: torch.zeros(1, 3, 2), K.ACTION_IS_PAD_KEY: torch.tensor([[False, False, True]])}
    prediction = torch.tensor([[[1.0, 1.0], [3.0, 3.0], [100.0, 100.0]]])
    assert _chunk_error(prediction, td).tolist() == [5.0]  # (1 + 9) / 2 steps


def test_aed_model_depends_on_its_history(runs):
    windows = load_checkpoint_windows(runs["full"], runs["dataset"])
    rows = windows.select_rows(6, seed=0)
    result = history_reliance(windows, rows, steps=2, seed=0)
    assert result["windows"] == len(rows) and result["ratio"]["own"] == pytest.approx(1.0)
    assert result["mse"]["same_task"] != pytest.approx(result["mse"]["own"], rel=1e-6)
    # "own" is the plain chunk error of the unmodified windows with the same noise
    g = torch.Generator().manual_seed(0)
    td = next(windows.windows(rows, 64))
    noise = torch.randn(td.batch_size[0], windows.model.horizon, windows.model.action_dim, generator=g)
    own = _chunk_error(FlowMatchingSampler(windows.model, steps=2).sample(td, noise=noise), td).mean().item()
    assert result["mse"]["own"] == pytest.approx(own, rel=1e-5)


def test_history_free_model_is_unaffected(runs, train_run, tmp_path):
    windows = load_checkpoint_windows(train_run(tmp_path / "no_aed", runs["dataset"], ablation="-AED"),
                                      runs["dataset"])
    result = history_reliance(windows, windows.select_rows(6, seed=0), steps=2)
    assert result["mse"]["same_task"] == pytest.approx(result["mse"]["own"], rel=1e-6)
    assert result["mse"]["other_task"] == pytest.approx(result["mse"]["own"], rel=1e-6)


def test_an_input_the_model_cannot_read_has_a_ratio_of_one(runs):
    windows = load_checkpoint_windows(runs["full"], runs["dataset"])
    rows = windows.select_rows(6, seed=0)
    with torch.no_grad():  # cut the only path of the proprio into the model: its context token
        windows.model.state_embed.weight.zero_()
        windows.model.state_embed.bias.zero_()
    result = input_reliance(windows, rows, steps=2, seed=0)
    assert set(result["mse"]) == {"state", "instruction", "frames"} and result["windows"] == len(rows)
    assert result["ratio"]["state"] == {"same_task": pytest.approx(1.0), "other_task": pytest.approx(1.0)}
    assert result["ratio"]["frames"]["same_task"] != pytest.approx(1.0, rel=1e-4)
    # the frames of another task's window, and its instruction, change the chunk
    assert result["ratio"]["instruction"]["other_task"] != pytest.approx(1.0, rel=1e-4)
    assert result["own"] == pytest.approx(history_reliance(windows, rows, steps=2, seed=0)["mse"]["own"])
    with pytest.raises(ValueError, match=r"unknown inputs \['goal'\]"):
        input_reliance(windows, rows, inputs=("goal",))
