import pytest
import torch
from torchrl.data import RandomSampler, TensorDictReplayBuffer

from aed_rl.data import WindowSampler, WindowTransform, write_synthetic_dataset
from aed_rl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    FUTURE_IMAGE_KEY,
    HISTORY_ACTION_KEY,
    HISTORY_ACTION_VALID_KEY,
    HISTORY_IMAGE_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    STEP_KEY,
    TASK_ID_KEY,
)

H_H, V, H = 8, 4, 6  # k = 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("w") / "ds", lengths=(12, 7, 20, 3))


def _expected(dataset, row):
    """The window at global ``row``, indexed by hand, one time step at a time."""
    steps, norm = dataset.steps, dataset.normalizer
    ep = next(e for e in dataset.manifest.episodes if e["start"] <= row < e["start"] + e["length"])
    s, last = ep["start"], ep["start"] + ep["length"] - 1
    hist, valid = [], []
    for j in range(row - H_H, row):
        valid.append(j >= s)
        hist.append(norm.normalize(steps[ACTION_KEY][j]) if j >= s else torch.zeros(4))
    chunk = [norm.normalize(steps[ACTION_KEY][min(j, last)]) for j in range(row, row + H)]
    pad = [j > last for j in range(row, row + H)]
    k = H_H // V
    past = [steps[IMAGE_KEY][max(row - i * k, s)] for i in range(V, -1, -1)]
    future = [steps[IMAGE_KEY][min(row + i * k, last)] for i in range(1, V + 1)]
    return dict(hist=torch.stack(hist), valid=torch.tensor(valid), chunk=torch.stack(chunk), pad=torch.tensor(pad),
                past=torch.stack(past), future=torch.stack(future))


@pytest.mark.parametrize("where", ["first", "second", "mid", "last", "short-episode"])
def test_window_matches_hand_indexed_storage(dataset, where):
    ep = dataset.manifest.episodes[2 if where != "short-episode" else 3]
    row = {"first": ep["start"], "second": ep["start"] + 1, "mid": ep["start"] + 9,
           "last": ep["start"] + ep["length"] - 1, "short-episode": ep["start"] + 1}[where]
    out = WindowSampler(dataset, history=H_H, intervals=V, horizon=H)(torch.tensor([row]))[0]
    exp = _expected(dataset, row)
    torch.testing.assert_close(out[HISTORY_ACTION_KEY], exp["hist"])
    assert torch.equal(out[HISTORY_ACTION_VALID_KEY], exp["valid"])
    torch.testing.assert_close(out[ACTION_CHUNK_KEY], exp["chunk"])
    assert torch.equal(out[ACTION_IS_PAD_KEY], exp["pad"])
    assert torch.equal(out[HISTORY_IMAGE_KEY], exp["past"])
    assert torch.equal(out[FUTURE_IMAGE_KEY], exp["future"])
    assert torch.equal(out[IMAGE_KEY], dataset.steps[IMAGE_KEY][row])
    assert torch.equal(out[STATE_KEY], dataset.steps[STATE_KEY][row])
    assert out[TASK_ID_KEY] == ep["task_id"] and out[STEP_KEY] == row - ep["start"]
    assert out[INSTRUCTION_KEY] == dataset.manifest.instructions[ep["task_id"]]


def test_first_step_has_no_history_and_last_step_is_all_padding_after_itself(dataset):
    ep = dataset.manifest.episodes[0]
    sampler = WindowSampler(dataset, history=H_H, intervals=V, horizon=H)
    first, last = sampler(torch.tensor([ep["start"], ep["start"] + ep["length"] - 1]))
    assert not first[HISTORY_ACTION_VALID_KEY].any() and (first[HISTORY_ACTION_KEY] == 0).all()
    assert (first[HISTORY_IMAGE_KEY] == first[IMAGE_KEY]).all()  # first frame repeated
    assert last[ACTION_IS_PAD_KEY].tolist() == [False] + [True] * (H - 1)
    assert (last[FUTURE_IMAGE_KEY] == last[IMAGE_KEY]).all()  # last frame repeated


def test_sizes_come_from_arguments(dataset):
    batch = WindowSampler(dataset, history=32, intervals=8, horizon=32).sample(5)
    assert batch[HISTORY_ACTION_KEY].shape == (5, 32, 4) and batch[ACTION_CHUNK_KEY].shape == (5, 32, 4)
    assert batch[HISTORY_IMAGE_KEY].shape == (5, 9, 3, 16, 32) and batch[FUTURE_IMAGE_KEY].shape == (5, 8, 3, 16, 32)
    with pytest.raises(ValueError, match="divisible"):
        WindowSampler(dataset, history=10, intervals=4)


def test_normalised_actions_are_in_range_and_invert(dataset):
    batch = WindowSampler(dataset, history=H_H, intervals=V, horizon=H, with_images=False).sample(64)
    chunk = batch[ACTION_CHUNK_KEY]
    assert chunk.min() >= -1 - 1e-6 and chunk.max() <= 1 + 1e-6
    raw = dataset.normalizer.unnormalize(chunk[:, 0])
    torch.testing.assert_close(raw, dataset.steps[ACTION_KEY][batch["episode_id"] * 0 + _rows(dataset, batch)])


def _rows(dataset, batch):
    starts = torch.tensor([e["start"] for e in dataset.manifest.episodes])
    return starts[batch["episode_id"]] + batch[STEP_KEY]


def test_replay_buffer_transform_gives_the_same_windows(dataset):
    sampler = WindowSampler(dataset, history=H_H, intervals=V, horizon=H)
    rb = TensorDictReplayBuffer(storage=dataset.storage(), sampler=RandomSampler(), batch_size=16,
                                transform=WindowTransform(sampler))
    batch = rb.sample()
    direct = sampler(_rows(dataset, batch))
    for key in (HISTORY_ACTION_KEY, ACTION_CHUNK_KEY, HISTORY_IMAGE_KEY, FUTURE_IMAGE_KEY, ACTION_IS_PAD_KEY):
        assert torch.equal(batch[key], direct[key]), key


def test_bad_index_is_a_value_error(dataset):
    sampler = WindowSampler(dataset)
    with pytest.raises(ValueError, match="out of range"):
        sampler(torch.tensor([len(dataset)]))
    with pytest.raises(ValueError, match="int64"):
        sampler(torch.tensor([0.5]))


@pytest.mark.parametrize("row", [0, 5, 11, 12, 19, 38, 41])
def test_window_features_gather_the_frames_of_the_images(dataset, row):
    from aed_rl.data import WindowFeature
    from aed_rl.keys import FUTURE_IS_PAD_KEY

    rows = torch.arange(len(dataset), dtype=torch.float32)[:, None]  # feature of row i = i
    tasks = torch.tensor([[10.0], [20.0]])
    features = [WindowFeature(("f", "history"), rows, "history"), WindowFeature(("f", "future"), rows, "future"),
                WindowFeature(("f", "transition"), rows, "transition"), WindowFeature(("f", "step"), rows, "step"),
                WindowFeature(("f", "task"), tasks, "task")]
    out = WindowSampler(dataset, history=H_H, intervals=V, horizon=H, features=features)(torch.tensor([row]))[0]
    frame_row = out[HISTORY_IMAGE_KEY][:, 0, 0, 0].long()  # channel 0 of a synthetic frame is its row % 251
    assert out["f", "history"][:, 0].long().tolist() == frame_row.tolist()
    future_row = out[FUTURE_IMAGE_KEY][:, 0, 0, 0].long()
    assert out["f", "future"][:, 0].long().tolist() == future_row.tolist()
    assert out["f", "transition"][:, 0].long().tolist() == [row] + future_row.tolist()
    assert out["f", "step"].item() == row and out["f", "task"].item() == tasks[out[TASK_ID_KEY], 0].item()
    ep = next(e for e in dataset.manifest.episodes if e["start"] <= row < e["start"] + e["length"])
    last = ep["start"] + ep["length"] - 1
    expected_pad = [row + i * (H_H // V) > last for i in range(1, V + 1)]
    assert out[FUTURE_IS_PAD_KEY].tolist() == expected_pad


def test_a_feature_with_the_wrong_row_count_is_refused(dataset):
    from aed_rl.data import WindowFeature

    with pytest.raises(ValueError, match="expected 42"):
        WindowSampler(dataset, features=[WindowFeature("x", torch.zeros(5, 2), "step")])
    with pytest.raises(ValueError, match="span"):
        WindowFeature("x", torch.zeros(5, 2), "later")
