"""LeRobot v3 datasets in and out (``aed_rl.data.lerobot``, ``aed-rl import-lerobot`` / ``export-lerobot``).

The hand-built dataset follows LeRobot's v3 layout as its documentation and code define it: ``meta/info.json``
(features, fps, path templates), ``meta/tasks.parquet`` (the task text as pandas' named index ``task``),
``meta/episodes/chunk-000/file-000.parquet`` and one data parquet and one MP4 per camera holding both episodes,
the second episode located by its ``videos/<key>/from_timestamp``; and one spread over several chunks and files.
"""
import json
import sys

import av  # the 'lerobot' extra, which run.sh installs
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from aed_rl.cli import main
from aed_rl.data import DemonstrationDataset, from_lerobot, to_lerobot, write_synthetic_dataset
from aed_rl.data.lerobot import MissingExtra
from aed_rl.keys import (ACTION_KEY, EPISODE_ID_KEY, IMAGE_KEY, NEXT_SUCCESS_KEY, REWARD_KEY, STATE_KEY, STEP_KEY,
                         SUCCESS_KEY, TASK_ID_KEY)

#: Per-pixel tolerance after H.264 (crf 10, yuv420p): the largest error measured on these frames was 2 (3 at fps 20).
CODEC_TOLERANCE = 4
FPS = 10
LENGTHS = (4, 3)
CAMERAS = ("observation.images.top", "observation.images.wrist")
TASKS = ("Pick up the cube.", "Open the drawer.")
HEIGHT, WIDTH = 24, 32  # the source videos are not square: the import resizes the whole view


def level(camera: int, frame: int) -> int:
    """The grey level of global frame ``frame`` of camera ``camera`` in the hand-built videos."""
    return 20 + 15 * frame if camera == 0 else 235 - 15 * frame  # 14 frames at most


def write_video(path, levels):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        stream.options = {"crf": "10"}
        for i, value in enumerate(levels):
            frame = av.VideoFrame.from_ndarray(np.full((HEIGHT, WIDTH, 3), value, np.uint8), format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


#: Where each episode's rows live: ``(data file, video file, episodes-metadata file)``, each ``(chunk, file)``.
ONE_FILE = ((0, 0), (0, 0), (0, 0))


def make_v3_dataset(root, lengths=LENGTHS, tasks=(1, 0), placement=(ONE_FILE, ONE_FILE)):
    """Episodes of ``lengths`` frames and task indices ``tasks``, two cameras, written where ``placement`` says:
    by default two episodes (tasks 1 then 0) of 4 and 3 frames, everything in chunk 0, file 0. The episodes of a
    file follow each other in episode order; a video's frames of global frame ``g`` show :func:`level` ``(c, g)``.
    Returns the actions and states of every frame, in episode order."""
    n = sum(lengths)
    starts = np.cumsum((0,) + tuple(lengths[:-1]))
    actions = np.arange(n * 3, dtype=np.float32).reshape(n, 3) / 10
    states = -np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    features = {
        "action": {"dtype": "float32", "shape": [3], "names": ["x", "y", "gripper"]},
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["q0", "q1"]},
        **{cam: {"dtype": "video", "shape": [HEIGHT, WIDTH, 3], "names": ["height", "width", "channels"],
                 "info": {"video.fps": FPS, "video.codec": "h264", "video.pix_fmt": "yuv420p"}} for cam in CAMERAS},
        **{k: {"dtype": d, "shape": [1], "names": None} for k, d in
           [("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
            ("task_index", "int64")]},
    }
    info = {"codebase_version": "v3.0", "robot_type": "so101", "total_episodes": len(lengths), "total_frames": n,
            "total_tasks": 2, "chunks_size": 1000, "fps": FPS, "splits": {"train": f"0:{len(lengths)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pandas_meta = {"index_columns": ["task"], "columns": [{"name": "task_index"}, {"name": "task"}]}
    pq.write_table(pa.table({"task_index": [0, 1], "task": list(TASKS)},
                            schema=pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                                             metadata={"pandas": json.dumps(pandas_meta)})),
                   root / "meta" / "tasks.parquet")
    data, videos, metas = {}, {}, {}  # (chunk, file) -> the episodes placed there
    for e, (data_at, video_at, meta_at) in enumerate(placement):
        data.setdefault(data_at, []).append(e)
        videos.setdefault(video_at, []).append(e)
        metas.setdefault(meta_at, []).append(e)
    video_start = {e: sum(lengths[o] for o in eps[:eps.index(e)]) / FPS for eps in videos.values() for e in eps}
    for (chunk, file), eps in metas.items():
        rows = [{"episode_index": e, "tasks": [TASKS[tasks[e]]], "length": lengths[e],
                 "data/chunk_index": placement[e][0][0], "data/file_index": placement[e][0][1],
                 "dataset_from_index": int(starts[e]), "dataset_to_index": int(starts[e] + lengths[e]),
                 **{f"videos/{cam}/{column}": value for cam in CAMERAS for column, value in
                    [("chunk_index", placement[e][1][0]), ("file_index", placement[e][1][1]),
                     ("from_timestamp", video_start[e]), ("to_timestamp", video_start[e] + lengths[e] / FPS)]}}
                for e in eps]
        path = root / "meta" / "episodes" / f"chunk-{chunk:03d}" / f"file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path)
    for (chunk, file), eps in data.items():
        frames = np.concatenate([np.arange(starts[e], starts[e] + lengths[e]) for e in eps])
        episode = np.repeat(eps, [lengths[e] for e in eps])
        frame = frames - starts[episode]
        path = root / "data" / f"chunk-{chunk:03d}" / f"file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({
            "action": pa.FixedSizeListArray.from_arrays(pa.array(actions[frames].reshape(-1)), 3),
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(states[frames].reshape(-1)), 2),
            "timestamp": pa.array(frame / FPS, pa.float32()), "frame_index": frame, "episode_index": episode,
            "index": frames, "task_index": np.asarray(tasks)[episode],
        }), path)
    for (chunk, file), eps in videos.items():
        frames = [g for e in eps for g in range(starts[e], starts[e] + lengths[e])]
        for c, cam in enumerate(CAMERAS):
            write_video(root / "videos" / cam / f"chunk-{chunk:03d}" / f"file-{file:03d}.mp4",
                        [level(c, g) for g in frames])
    return actions, states


def test_export_then_import_gives_back_the_steps_episodes_and_instructions_frames_within_the_codec(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", lengths=(6, 3, 5), image_size=16, action_dim=3, state_dim=2,
                                 rewards=True)
    to_lerobot(ds, tmp_path / "lr", fps=FPS)
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    assert info["features"]["next.reward"] == {"dtype": "float32", "shape": [1], "names": None}
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 14 and info["total_episodes"] == 3
    assert [k for k, f in info["features"].items() if f["dtype"] == "video"] == \
        ["observation.images.left", "observation.images.right"]
    meta = pq.read_table(tmp_path / "lr" / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [m["dataset_from_index"] for m in meta] == [0, 6, 9]
    assert [m["videos/observation.images.left/from_timestamp"] for m in meta] == [0.0, 0.6, 0.9]
    assert pq.read_table(tmp_path / "lr" / "meta" / "tasks.parquet").to_pydict() == \
        {"task_index": [0, 1], "task": ["Do task 0.", "Do task 1."]}

    back = from_lerobot(tmp_path / "lr", tmp_path / "back", image_size=16)
    assert back.manifest.rewards
    for key in (ACTION_KEY, STATE_KEY, EPISODE_ID_KEY, STEP_KEY, TASK_ID_KEY, SUCCESS_KEY, REWARD_KEY,
                NEXT_SUCCESS_KEY):
        assert torch.equal(back.steps.get(key), ds.steps.get(key)), key
    assert back.manifest.episodes == ds.manifest.episodes
    assert back.manifest.instructions == ds.manifest.instructions
    assert back.manifest.arm_mask == ds.manifest.arm_mask  # through the feature names arm_i / gripper_i
    assert back.manifest.cameras == ds.manifest.cameras
    error = (back.steps.get(IMAGE_KEY).int() - ds.steps.get(IMAGE_KEY).int()).abs()
    assert 0 < error.max() <= CODEC_TOLERANCE and error.float().mean() < 1.5


def test_a_v3_dataset_imports_with_frames_located_by_the_episode_timestamps_and_the_chosen_camera_order(tmp_path):
    actions, states = make_v3_dataset(tmp_path / "lr")
    ds = from_lerobot(tmp_path / "lr", tmp_path / "ds", image_size=8, cameras=[CAMERAS[1], CAMERAS[0]])
    m = ds.manifest
    assert (m.cameras, m.image_shape) == (["wrist", "top"], (3, 8, 16))
    assert m.tasks == m.instructions == list(TASKS)
    assert [ep["task_id"] for ep in m.episodes] == [1, 0] and [ep["length"] for ep in m.episodes] == list(LENGTHS)
    assert m.arm_mask == [True, True, False]  # the dimension named "gripper"
    assert torch.equal(ds.steps.get(ACTION_KEY), torch.from_numpy(actions))
    assert torch.equal(ds.steps.get(STATE_KEY), torch.from_numpy(states))
    images = ds.steps.get(IMAGE_KEY).float()
    for g in range(sum(LENGTHS)):  # episode 1's frames come from 0.4 s on in the shared file, not from 0
        wrist, top = images[g, :, :, :8].mean(), images[g, :, :, 8:].mean()
        assert abs(wrist - level(1, g)) <= CODEC_TOLERANCE and abs(top - level(0, g)) <= CODEC_TOLERANCE, g
    assert not ds.steps.get(SUCCESS_KEY).any()


def test_episodes_spread_over_chunks_and_files_import_in_episode_order(tmp_path):
    """As LeRobot splits a large dataset: data, videos and episode metadata each over several chunks and files,
    not in the same way (episode 2's rows open their data file but follow episode 1 in the video file), and the
    metadata files listing the episodes out of order."""
    lengths, tasks = (4, 3, 5, 2), (1, 0, 0, 1)
    placement = (((0, 0), (0, 0), (0, 1)), ((0, 1), (0, 0), (0, 1)),
                 ((1, 0), (0, 0), (0, 0)), ((1, 0), (1, 0), (0, 0)))
    actions, states = make_v3_dataset(tmp_path / "lr", lengths, tasks, placement)
    assert len(list((tmp_path / "lr" / "data").rglob("*.parquet"))) == 3
    ds = from_lerobot(tmp_path / "lr", tmp_path / "ds", image_size=8)
    assert [(ep["task_id"], ep["length"]) for ep in ds.manifest.episodes] == list(zip(tasks, lengths))
    assert torch.equal(ds.steps.get(ACTION_KEY), torch.from_numpy(actions))
    assert torch.equal(ds.steps.get(STATE_KEY), torch.from_numpy(states))
    assert ds.steps.get(STEP_KEY).tolist() == [t for T in lengths for t in range(T)]
    images = ds.steps.get(IMAGE_KEY).float()
    for g in range(sum(lengths)):  # the last episode's frames start its own video file, from 0 s
        top, wrist = images[g, :, :, :8].mean(), images[g, :, :, 8:].mean()
        assert abs(top - level(0, g)) <= CODEC_TOLERANCE and abs(wrist - level(1, g)) <= CODEC_TOLERANCE, g


def _drop_last_row(root):
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows - 1), path)


def _break_video(root):
    (root / "videos" / CAMERAS[0] / "chunk-000" / "file-000.mp4").write_bytes(b"not an mp4 " * 50)


def _set_version(root):
    path = root / "meta" / "info.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {"codebase_version": "v2.1"}))


@pytest.mark.parametrize("damage, options, names", [
    (None, {"state": "observation.joints"}, ["meta/info.json", "'observation.joints'"]),
    (_drop_last_row, {}, ["data/chunk-000/file-000.parquet", "episode 1 has 2 rows",
                          "meta/episodes/chunk-000/file-000.parquet gives it length 3"]),
    (_break_video, {}, [f"videos/{CAMERAS[0]}/chunk-000/file-000.mp4", "unreadable video"]),
    (_set_version, {}, ["meta/info.json", "codebase_version is 'v2.1'"]),
], ids=["missing feature", "short step table", "unreadable video", "codebase v2.1"])
def test_bad_input_is_refused_naming_the_file_and_nothing_is_left_at_the_destination(tmp_path, damage, options, names):
    make_v3_dataset(tmp_path / "lr")
    if damage is not None:
        damage(tmp_path / "lr")
    with pytest.raises(ValueError) as refused:
        from_lerobot(tmp_path / "lr", tmp_path / "ds", image_size=8, **options)
    for name in names:
        assert name in str(refused.value)
    assert not (tmp_path / "ds").exists()


def test_the_commands_export_and_import_and_refuse_in_one_line(tmp_path, capsys):
    write_synthetic_dataset(tmp_path / "ds", lengths=(4, 3), image_size=8, action_dim=2, state_dim=2)
    assert main(["export-lerobot", str(tmp_path / "ds"), str(tmp_path / "lr")]) == 0
    assert main(["import-lerobot", str(tmp_path / "lr"), str(tmp_path / "back"), "--image-size", "8",
                 "--cameras", "observation.images.right", "--gripper-dims", "0"]) == 0
    back = DemonstrationDataset(tmp_path / "back")
    assert (back.manifest.cameras, back.manifest.arm_mask, len(back)) == (["right"], [False, True], 7)
    assert not back.manifest.rewards  # a dataset without rewards exports no next.reward
    capsys.readouterr()
    assert main(["import-lerobot", str(tmp_path / "lr"), str(tmp_path / "other"), "--action", "act"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "meta/info.json: no feature 'act'" in err
    assert main(["export-lerobot", str(tmp_path / "ds"), str(tmp_path / "lr")]) == 2  # not empty: refused
    assert "not an empty directory" in capsys.readouterr().err


def test_without_the_extra_both_directions_refuse_naming_it(tmp_path, monkeypatch):
    ds = write_synthetic_dataset(tmp_path / "ds", lengths=(2,), image_size=8)
    monkeypatch.setitem(sys.modules, "av", None)  # as if PyAV were not installed
    for call in (lambda: to_lerobot(ds, tmp_path / "lr"), lambda: from_lerobot(tmp_path / "lr", tmp_path / "x")):
        with pytest.raises(MissingExtra, match=r"the 'lerobot' extra: pip install 'aed-rl\[lerobot\]'"):
            call()
    assert not (tmp_path / "lr").exists() and not (tmp_path / "x").exists()
