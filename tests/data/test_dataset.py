import hashlib
import json
import re
import shutil
import struct

import pytest
import torch
from tensordict import TensorDict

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
    with pytest.raises(ValueError, match=r"steps/observation/meta.json: missing"):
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
    with pytest.raises(ValueError, match=r"^DatasetWriter: image_size is 4.0, expected int$"):
        DatasetWriter(tmp_path / "other", tasks=["a"], instructions=["Do a."], cameras=["l"], image_size=4.0,
                      action_dim=1, state_dim=1, arm_mask=[True], capacity=5)
    assert not (tmp_path / "other").exists()  # refused before anything is written


def test_normalizer_validation():
    with pytest.raises(ValueError, match="below minimum"):
        MinMaxNormalizer([1.0], [0.0])
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 2\)"):
        MinMaxNormalizer([0.0, 0.0], [1.0, 1.0]).normalize(torch.zeros(3))


def _patch(file, offset, data: bytes):
    with open(file, "r+b") as f:
        f.seek(offset)
        f.write(data)


def test_the_dataset_is_mapped_read_only(dataset):
    file = dataset.path / "steps" / "action.memmap"
    before = file.read_bytes()
    again = DemonstrationDataset(dataset.path)
    again.steps[ACTION_KEY][0] = 99.0  # an in-place write by mistake stays in memory
    assert again.steps[ACTION_KEY][0, 0] == 99.0
    assert file.read_bytes() == before and torch.equal(DemonstrationDataset(dataset.path).steps[ACTION_KEY],
                                                       dataset.steps[ACTION_KEY])


@pytest.mark.parametrize("name", ["action.memmap", "observation/image.memmap", "observation/state.memmap"])
def test_a_truncated_step_file_is_refused_and_left_as_it_is(dataset, name):
    file = dataset.path / "steps" / name
    cut = file.read_bytes()[:-5]
    file.write_bytes(cut)
    expected = rf"^{re.escape(str(file))}: {len(cut)} bytes, expected {len(cut) + 5} "
    with pytest.raises(ValueError, match=expected):
        DemonstrationDataset(dataset.path)
    assert file.read_bytes() == cut  # not regrown with zeros


@pytest.mark.parametrize("name,width", [("observation/state.memmap", 7), ("action.memmap", 4)])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_state_or_action_is_refused_naming_file_and_row(dataset, name, width, bad):
    file = dataset.path / "steps" / name
    _patch(file, (11 * width + 2) * 4, struct.pack("<f", bad))
    _patch(file, (15 * width + 1) * 4, struct.pack("<f", -bad))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(file))}: row 11 holds NaN or infinity"):
        DemonstrationDataset(dataset.path)


def test_writer_refuses_non_finite_rows(tmp_path):
    writer = _make_writer(tmp_path / "ds")
    episode = _episode(5)
    episode[STATE_KEY][3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"'observation', 'state'.*NaN or infinity in row 3"):
        writer.add_episode(episode, task_id=0)


def test_close_records_the_hash_of_each_step_files_rows(tmp_path):
    writer = _make_writer(tmp_path / "ds", capacity=50)  # 43 rows of capacity stay unused
    writer.add_episode(_episode(4), task_id=0)
    writer.add_episode(_episode(3, fill=2), task_id=1)
    hashes = writer.close().step_hashes
    assert sorted(hashes) == ["action.memmap", "episode_id.memmap", "observation/image.memmap",
                              "observation/state.memmap", "step.memmap", "success.memmap", "task_id.memmap"]
    image = (tmp_path / "ds" / "steps" / "observation" / "image.memmap").read_bytes()
    assert len(image) == 50 * 96  # ... and only the 7 rows in use are hashed
    assert hashes["observation/image.memmap"] == hashlib.sha256(image[:7 * 96]).hexdigest()
    ds = DemonstrationDataset(tmp_path / "ds")
    assert ds.manifest.step_hashes == hashes == ds.content_hashes()


def test_changed_step_data_is_refused_naming_the_file_and_an_older_dataset_is_hashed(dataset):
    file = dataset.path / "steps" / "observation" / "image.memmap"
    _patch(file, 100, bytes([7]))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(file))}: content differs from the SHA-256"):
        DemonstrationDataset(dataset.path).content_hashes()
    path = dataset.path / "manifest.json"
    path.write_text(json.dumps({k: v for k, v in json.loads(path.read_text()).items() if k != "step_hashes"}))
    older = DemonstrationDataset(dataset.path)  # written before aed_rl recorded hashes: still loads
    assert older.manifest.step_hashes == {}
    assert older.content_hashes()["observation/image.memmap"] == hashlib.sha256(file.read_bytes()).hexdigest()


@pytest.mark.parametrize("storage", ["../elsewhere", "/tmp/elsewhere", ".", "", "steps/../../x", "..\\x"])
def test_a_storage_outside_the_dataset_directory_is_refused(dataset, storage):
    path = dataset.path / "manifest.json"
    path.write_text(json.dumps(dict(json.loads(path.read_text()), storage=storage)))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: storage is .*expected a sub-directory"):
        DemonstrationDataset(dataset.path)


@pytest.mark.parametrize("field,value", [
    ("image_size", "16"), ("image_size", True), ("image_size", 16.0), ("num_steps", None), ("tasks", ["task-0", 1]),
    ("tasks", "task-0"), ("arm_mask", [1, 1, 1, 0]), ("action_min", [0.0, "a", 0.0, 0.0]),
    ("action_max", [1.0, float("inf"), 1.0, 1.0]), ("action_scale_floor", float("nan")),
    ("episodes", [{"task_id": 0, "start": "0", "length": 5}]), ("expert_success", []),
    ("step_hashes", {"action.memmap": 3}), ("storage", ["steps"]),
])
def test_a_field_of_the_wrong_type_is_refused_naming_it(dataset, field, value):
    path = dataset.path / "manifest.json"
    path.write_text(json.dumps(dict(json.loads(path.read_text()), **{field: value})))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {field} is .*, expected "):
        DemonstrationDataset(dataset.path)


@pytest.fixture()
def small_disk(tmp_path):
    """A real 1 MiB file system (tmpfs; needs root, skipped where mounting is not allowed)."""
    import subprocess

    mount = tmp_path / "disk"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=True)


def test_a_disk_that_fills_during_collection_is_a_disk_full_error_not_a_sigbus(small_disk):
    """The step files are sparse: without blocks allocated before each episode, the write that finds the disk
    full is a SIGBUS (the old writer died of it, exit -7, without a word)."""
    import subprocess
    import sys

    script = f"""
import torch
from tests.data.test_dataset import _episode, _make_writer
from aed_rl.files import DiskFull
writer = _make_writer({str(small_disk / 'ds')!r}, capacity=20_000)
try:
    for _ in range(200):
        writer.add_episode(_episode(100), task_id=0)
except DiskFull as err:
    print(err)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    last = out.stdout.strip().splitlines()[-1]  # torchrl logs its storage's creation to stdout before it
    assert last.startswith("disk full") and "image.memmap" in last, out.stdout
