import json
import shutil

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict

from aed_rl.data import DatasetWriter, DemonstrationDataset, MinMaxNormalizer, write_synthetic_dataset
from aed_rl.keys import ACTION_KEY, EPISODE_ID_KEY, IMAGE_KEY, STATE_KEY, STEP_KEY, SUCCESS_KEY, TASK_ID_KEY


def _make_writer(path, capacity=50):
    return DatasetWriter(path, tasks=["a", "b"], instructions=["Do a.", "Do b."], cameras=["l", "r"],
                         image_size=4, action_dim=3, state_dim=2, arm_mask=[True, True, False], capacity=capacity)


def _episode(T, fill=1):
    return TensorDict({IMAGE_KEY: torch.full((T, 3, 4, 8), fill, dtype=torch.uint8), STATE_KEY: torch.randn(T, 2),
                       ACTION_KEY: torch.rand(T, 3), SUCCESS_KEY: torch.zeros(T, dtype=torch.bool)}, [T])


@pytest.fixture()
def dataset(tmp_path):
    return write_synthetic_dataset(tmp_path / "ds", lengths=(5, 9, 4))


def test_rows_and_manifest(dataset):
    m = dataset.manifest
    assert m.tasks == ["task-0", "task-1"] and m.arm_mask == [True, True, True, False]
    assert [e["length"] for e in m.episodes] == [5, 9, 4] and m.num_steps == len(dataset) == 18
    ep = dataset.episode(1)
    assert ep[EPISODE_ID_KEY].tolist() == [1] * 9 and ep[STEP_KEY].tolist() == list(range(9))
    assert ep[TASK_ID_KEY].tolist() == [1] * 9 and ep[IMAGE_KEY].dtype == torch.uint8
    assert ep[SUCCESS_KEY].tolist() == [False] * 7 + [True] * 2


def test_memmap_reload_is_identical(dataset):
    again = DemonstrationDataset(dataset.path)
    assert again.manifest == dataset.manifest
    for key in (IMAGE_KEY, STATE_KEY, ACTION_KEY, EPISODE_ID_KEY, TASK_ID_KEY, STEP_KEY, SUCCESS_KEY):
        assert torch.equal(again.steps[key], dataset.steps[key]), key
    assert isinstance(again.steps[IMAGE_KEY], MemoryMappedTensor)  # read lazily from disk


def test_min_max_stats_match_the_data(dataset):
    actions = dataset.steps[ACTION_KEY]
    assert dataset.manifest.action_min == actions.amin(0).tolist()
    assert dataset.manifest.action_max == actions.amax(0).tolist()
    normalised = dataset.normalizer.normalize(actions)
    torch.testing.assert_close(normalised.amin(0), -torch.ones(4))
    torch.testing.assert_close(normalised.amax(0), torch.ones(4))


def test_constant_dimension_uses_the_scale_floor(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", num_tasks=1)  # gripper dim constant 0
    norm = ds.normalizer
    assert norm.scale[-1] == ds.manifest.action_scale_floor
    x = ds.steps[ACTION_KEY]
    assert torch.isfinite(norm.normalize(x)).all()
    torch.testing.assert_close(norm.unnormalize(norm.normalize(x)), x)


def test_interrupted_write_is_refused(tmp_path):
    writer = _make_writer(tmp_path / "ds")
    writer.add_episode(_episode(4), task_id=0)  # ... and the process dies before close()
    with pytest.raises(ValueError, match=r"manifest\.json: missing.*interrupted"):
        DemonstrationDataset(tmp_path / "ds")


def test_foreign_and_mismatched_directories_are_refused(dataset, tmp_path):
    with pytest.raises(ValueError, match="manifest.json: missing"):
        DemonstrationDataset(tmp_path / "nothing-here")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "manifest.json").write_text(json.dumps({"format": "lerobot"}))
    with pytest.raises(ValueError, match="format is 'lerobot', expected 'aed_rl.demonstrations'"):
        DemonstrationDataset(tmp_path / "foreign")
    (tmp_path / "foreign" / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        DemonstrationDataset(tmp_path / "foreign")

    path = dataset.path / "manifest.json"
    raw = json.loads(path.read_text())
    path.write_text(json.dumps(dict(raw, state_dim=5)))
    with pytest.raises(ValueError, match=r"steps: .*observation.*state.*manifest expects"):
        DemonstrationDataset(dataset.path)
    path.write_text(json.dumps(dict(raw, num_steps=raw["num_steps"] + 1)))
    with pytest.raises(ValueError, match="episodes cover 18 steps but num_steps=19"):
        DemonstrationDataset(dataset.path)
    path.write_text(json.dumps(dict(raw, format_version=99)))
    with pytest.raises(ValueError, match="format_version is 99"):
        DemonstrationDataset(dataset.path)
    path.write_text(json.dumps(raw))
    shutil.rmtree(dataset.path / "steps" / "observation")
    with pytest.raises(ValueError, match="steps: cannot load the step storage|steps: .*manifest expects"):
        DemonstrationDataset(dataset.path)


def test_writer_checks_its_input(tmp_path):
    writer = _make_writer(tmp_path / "ds", capacity=6)
    with pytest.raises(ValueError, match=r"'observation', 'image'.*\(4, \*\(3, 4, 8\)\)"):
        writer.add_episode(_episode(4).set(IMAGE_KEY, torch.zeros(4, 3, 4, 4, dtype=torch.uint8)), task_id=0)
    with pytest.raises(ValueError, match="task_id=2"):
        writer.add_episode(_episode(4), task_id=2)
    with pytest.raises(ValueError, match="exceed capacity=6"):
        writer.add_episode(_episode(7), task_id=0)
    with pytest.raises(ValueError, match="no episodes"):
        writer.close()
    writer.add_episode(_episode(3), task_id=1)
    writer.close()
    with pytest.raises(ValueError, match="already holds a dataset"):
        _make_writer(tmp_path / "ds")


def test_normalizer_validation():
    with pytest.raises(ValueError, match="below minimum"):
        MinMaxNormalizer([1.0], [0.0])
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 2\)"):
        MinMaxNormalizer([0.0, 0.0], [1.0, 1.0]).normalize(torch.zeros(3))
