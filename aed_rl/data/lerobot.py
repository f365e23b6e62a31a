"""LeRobot datasets (layout ``v3.0``) in and out of the project's dataset format, without the ``lerobot`` package.

A LeRobot v3 dataset directory holds::

    meta/info.json                 codebase_version, fps, features (dtype, shape, names), path templates
    meta/tasks.parquet             task text (the pandas index, column ``task``) -> ``task_index``
    meta/episodes/chunk-XXX/file-YYY.parquet
                                   one row per episode: ``episode_index``, ``tasks``, ``length``,
                                   ``dataset_from_index`` / ``dataset_to_index``, ``data/chunk_index``,
                                   ``data/file_index`` and per video feature ``videos/<key>/chunk_index``,
                                   ``videos/<key>/file_index``, ``videos/<key>/from_timestamp``,
                                   ``videos/<key>/to_timestamp``
    data/chunk-XXX/file-YYY.parquet
                                   one row per frame, several episodes a file: ``index``, ``episode_index``,
                                   ``frame_index``, ``timestamp`` (seconds from the episode start),
                                   ``task_index`` and one column per feature (``action``, ``observation.state``)
    videos/<key>/chunk-XXX/file-YYY.mp4
                                   one camera, several episodes back to back: frame ``i`` of an episode is
                                   the one shown at ``from_timestamp + timestamp[i]``

:func:`from_lerobot` reads one into a new :class:`~aed_rl.data.DatasetWriter` directory: every camera frame
resized to ``S x S`` and the views laid side by side (``IMAGE_KEY`` ``uint8 [3, S, n_cam * S]``, cameras
left to right in the chosen order), the action and state features as ``ACTION_KEY`` / ``STATE_KEY``, the
task text as task name and instruction. :func:`to_lerobot` writes the same layout back (parquet through
pyarrow, H.264 MP4 through PyAV). Both need the ``lerobot`` extra (``pip install 'aed-rl[lerobot]'``).
``docs/lerobot.md`` describes the mapping and what is refused.
"""
from __future__ import annotations

import json
import math
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from aed_rl.data.dataset import DatasetWriter, DemonstrationDataset, step_schema
from aed_rl.files import exclusive_directory, require_free_space, write_text_atomic
from aed_rl.keys import ACTION_KEY, IMAGE_KEY, NEXT_SUCCESS_KEY, REWARD_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["CODEBASE_VERSION", "MissingExtra", "from_lerobot", "to_lerobot"]

#: The LeRobot layout this module reads (any ``v3.x``) and writes.
CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
#: The per-frame feature holding the task-solved flag, read when present and written on export.
SUCCESS_FEATURE = "next.success"
#: LeRobot's reward of each frame's action (a dataset's ``REWARD_KEY``, with ``manifest.rewards``).
REWARD_FEATURE = "next.reward"
#: Camera features written by :func:`to_lerobot` are named ``CAMERA_PREFIX + camera``.
CAMERA_PREFIX = "observation.images."
#: Columns every data file has, whatever its features (LeRobot's defaults).
_INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                   "task_index": "int64"}


class MissingExtra(ImportError, ValueError):
    """pyarrow or PyAV is not installed: the message names the ``lerobot`` extra."""


def _require_extra(what: str):
    """``(pyarrow, pyarrow.parquet, av)``, or :class:`MissingExtra` naming the extra."""
    try:
        import av
        import pyarrow
        import pyarrow.parquet
    except ImportError as err:
        raise MissingExtra(f"{what} needs pyarrow and PyAV, the 'lerobot' extra: pip install 'aed-rl[lerobot]' "
                           f"({err.name} is not installed)") from err
    return pyarrow, pyarrow.parquet, av


# ---------------------------------------------------------------------------------------------------------------
# import


def from_lerobot(
    src: str | Path,
    dst: str | Path,
    *,
    image_size: int = 64,
    action: str = "action",
    state: str = "observation.state",
    cameras: Sequence[str] | None = None,
    gripper_dims: Sequence[int] | None = None,
) -> DemonstrationDataset:
    """Reads the LeRobot v3 dataset ``src`` into the new dataset directory ``dst``.

    Each episode becomes one episode of ``dst`` with its task; per frame ``t``: the frames of ``cameras``
    decoded at ``from_timestamp + timestamp[t]``, each resized to ``S x S`` (the whole view, aspect not
    kept) and laid side by side, ``uint8 [3, S, n_cam * S]``; ``action`` ``float32 [d_f]``; ``state``
    ``float32 [d_s]``; ``next.success`` when the dataset has it (else False).

    Args:
        src: the LeRobot dataset directory (``meta/info.json`` inside).
        dst: a new dataset directory (locked while it is written; removed again if the import fails and
            created it).

    Keyword Args:
        image_size: side ``S`` of each camera view.
        action: the feature stored as the action (1-D, float).
        state: the feature stored as the proprio state (1-D, float).
        cameras: video features, left to right in the stored frame (default: every ``video`` feature in
            ``info.json`` order).
        gripper_dims: the action dimensions that are grippers (the manifest's ``arm_mask`` is False there;
            default: those whose entry in the feature's ``names`` contains "gripper").

    Returns:
        the imported :class:`~aed_rl.data.DemonstrationDataset`.

    Raises:
        MissingExtra: pyarrow or PyAV is missing.
        ValueError: naming the file and what was expected: ``codebase_version`` not ``v3.x``; a feature
            missing or of another dtype / shape; a metadata or data column missing; an episode's rows not as
            many as its ``length``, or of several tasks; a video unreadable or without a frame at a
            requested timestamp; ``dst`` holding a dataset.
    """
    pa, pq, av = _require_extra("from_lerobot")
    src, dst = Path(src), Path(dst)
    if not isinstance(image_size, int) or image_size < 1:
        raise ValueError(f"from_lerobot: image_size must be a positive int, got {image_size!r}")
    info = _read_info(src)
    features, fps = info["features"], info["fps"]
    info_file = src / INFO_PATH
    action_dim = _vector_feature(features, action, info_file, "--action")
    state_dim = _vector_feature(features, state, info_file, "--state")
    cameras = _camera_features(features, cameras, info_file)
    if gripper_dims is None:
        arm_mask = _arm_mask_from_names(features[action], action_dim)
    elif bad := sorted(d for d in gripper_dims if not 0 <= d < action_dim):
        raise ValueError(f"from_lerobot: gripper_dims {bad} not in [0, {action_dim}) ({action!r} has {action_dim} "
                         "dimensions)")
    else:
        arm_mask = [i not in set(gripper_dims) for i in range(action_dim)]
    task_text = _read_tasks(src, pq)
    episodes = _read_episodes(src, pq, cameras)
    with_success, with_reward = SUCCESS_FEATURE in features, REWARD_FEATURE in features
    columns = ["episode_index", "frame_index", "timestamp", "task_index", action, state] + \
        ([SUCCESS_FEATURE] if with_success else []) + ([REWARD_FEATURE] if with_reward else [])
    data_path = info.get("data_path", DATA_PATH)
    video_path = info.get("video_path", VIDEO_PATH)

    texts = [task_text[i] for i in sorted(task_text)]
    capacity = sum(ep["length"] for ep in episodes)
    existed = dst.exists()
    try:
        with exclusive_directory(dst, "aed-rl import-lerobot"):
            writer = DatasetWriter(dst, tasks=texts, instructions=texts,
                                   cameras=[cam.removeprefix(CAMERA_PREFIX) for cam in cameras], image_size=image_size,
                                   action_dim=action_dim, state_dim=state_dim, arm_mask=arm_mask,
                                   capacity=capacity, rewards=with_reward)
            row_bytes = sum(dtype.itemsize * math.prod(shape) for dtype, shape in step_schema(writer.manifest).values())
            require_free_space(dst, capacity * row_bytes, f"importing {capacity} LeRobot frames")
            tables = _OneFileCache(lambda path: _read_table(path, pq, columns))
            videos = {cam: _OneFileCache(lambda path: _decode_video(path, av, image_size)) for cam in cameras}
            for ep in episodes:
                data_file = src / data_path.format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
                rows = _episode_rows(tables.get(data_file), ep, data_file, pa)
                task = _episode_task(rows, ep, data_file, task_text)
                timestamps = rows.column("timestamp").to_numpy().astype(np.float64)
                views = [_camera_frames(src / video_path.format(video_key=cam,
                                                                chunk_index=ep[f"videos/{cam}/chunk_index"],
                                                                file_index=ep[f"videos/{cam}/file_index"]),
                                        videos[cam], ep[f"videos/{cam}/from_timestamp"] + timestamps, fps,
                                        ep["episode_index"]) for cam in cameras]
                T = len(timestamps)
                success = _numbers(rows, SUCCESS_FEATURE).astype(bool) if with_success else np.zeros(T, dtype=bool)
                episode = TensorDict({
                    IMAGE_KEY: torch.from_numpy(np.concatenate(views, axis=-1)),
                    ACTION_KEY: torch.from_numpy(_vectors(rows, action, action_dim, data_file)),
                    STATE_KEY: torch.from_numpy(_vectors(rows, state, state_dim, data_file)),
                    SUCCESS_KEY: torch.from_numpy(success.reshape(T)),
                }, batch_size=[T])
                if with_reward:  # next.success is the action's outcome; the observation's is the one before
                    solved_by = torch.from_numpy(success.reshape(T))
                    episode.update({REWARD_KEY: torch.from_numpy(_numbers(rows, REWARD_FEATURE).astype(np.float32)),
                                    NEXT_SUCCESS_KEY: solved_by,
                                    SUCCESS_KEY: torch.cat([torch.zeros(1, dtype=torch.bool), solved_by[:-1]])})
                writer.add_episode(episode, task_id=texts.index(task))
            writer.close()
    except BaseException:
        if not existed:
            shutil.rmtree(dst, ignore_errors=True)
        raise
    return DemonstrationDataset(dst)


class _OneFileCache:
    """The last file's parsed content (episodes are read in order, several to a file)."""

    def __init__(self, load) -> None:
        self._load, self._path, self._value = load, None, None

    def get(self, path: Path):
        if path != self._path:
            self._value, self._path = self._load(path), path
        return self._value


def _read_info(src: Path) -> dict:
    path = src / INFO_PATH
    if not path.is_file():
        raise ValueError(f"{path}: missing; {src} is not a LeRobot dataset (v3 keeps its schema in {INFO_PATH})")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if not isinstance(version, str) or not version.startswith("v3."):
        raise ValueError(f"{path}: codebase_version is {version!r}, expected 'v3.x' (LeRobot's v3 layout; convert "
                         "an older dataset with LeRobot's v2.1 -> v3.0 conversion first)")
    if not isinstance(info.get("features"), dict):
        raise ValueError(f"{path}: 'features' is {_preview(info.get('features'))}, expected an object")
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise ValueError(f"{path}: fps is {fps!r}, expected a positive number")
    return info


def _vector_feature(features: dict, name: str, info_file: Path, flag: str) -> int:
    """The size ``d`` of 1-D float feature ``name``."""
    if name not in features:
        raise ValueError(f"{info_file}: no feature {name!r} (features: {sorted(features)}); choose one with {flag}")
    spec = features[name]
    shape = spec.get("shape") if isinstance(spec, dict) else None
    dtype = spec.get("dtype") if isinstance(spec, dict) else None
    if dtype not in ("float32", "float64") or not isinstance(shape, list) or len(shape) != 1 or shape[0] < 1:
        raise ValueError(f"{info_file}: feature {name!r} is {dtype} of shape {shape}, expected float32 [d]")
    return int(shape[0])


def _camera_features(features: dict, cameras: Sequence[str] | None, info_file: Path) -> list[str]:
    videos = [k for k, spec in features.items() if isinstance(spec, dict) and spec.get("dtype") == "video"]
    if cameras is None:
        if not videos:
            raise ValueError(f"{info_file}: no feature of dtype 'video' (features: {sorted(features)})")
        return videos
    if not cameras:
        raise ValueError("from_lerobot: cameras is empty; name at least one video feature")
    for cam in cameras:
        if cam not in features:
            raise ValueError(f"{info_file}: no feature {cam!r} (video features: {videos})")
        if cam not in videos:
            raise ValueError(f"{info_file}: feature {cam!r} is {features[cam].get('dtype')!r}, expected 'video' "
                             f"(video features: {videos})")
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"from_lerobot: cameras {list(cameras)} name a feature twice")
    return list(cameras)


def _arm_mask_from_names(spec: dict, dim: int) -> list[bool]:
    names = spec.get("names")
    if isinstance(names, dict) and len(names) == 1:  # {"motors": [...]}, as some LeRobot datasets write
        names = next(iter(names.values()))
    if not isinstance(names, list) or len(names) != dim:
        return [True] * dim
    return ["gripper" not in str(n).lower() for n in names]


def _read_table(path: Path, pq, columns: list[str] | None = None):
    if not path.is_file():
        raise ValueError(f"{path}: missing")
    try:
        schema = pq.read_schema(path)
        if columns is not None and (missing := [c for c in columns if c not in schema.names]):
            raise ValueError(f"{path}: no column {missing} (columns: {schema.names})")
        return pq.read_table(path, columns=columns)
    except OSError as err:  # pyarrow's ArrowInvalid / ArrowIOError on a file that is not parquet
        raise ValueError(f"{path}: not a readable parquet file ({err})") from err


def _read_tasks(src: Path, pq) -> dict[int, str]:
    """``task_index -> task text`` from ``meta/tasks.parquet`` (pandas writes the text as a named index)."""
    path = src / TASKS_PATH
    table = _read_table(path, pq)
    text = next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)
    if "task_index" not in table.column_names or text is None:
        raise ValueError(f"{path}: columns {table.column_names}, expected 'task_index' and 'task'")
    return dict(zip(table.column("task_index").to_pylist(), table.column(text).to_pylist()))


def _read_episodes(src: Path, pq, cameras: list[str]) -> list[dict]:
    """Every episode's metadata row, by ``episode_index``."""
    files = sorted((src / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise ValueError(f"{src / 'meta' / 'episodes'}: no chunk-*/file-*.parquet; not a LeRobot v3 dataset")
    columns = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
               "data/file_index"] + [f"videos/{cam}/{c}" for cam in cameras
                                     for c in ("chunk_index", "file_index", "from_timestamp")]
    episodes = []
    for path in files:
        for row in _read_table(path, pq, columns).to_pylist():
            if row["length"] is None or row["length"] < 1:
                raise ValueError(f"{path}: episode {row['episode_index']} has length {row['length']}, expected >= 1")
            episodes.append(dict(row, meta_file=path))
    episodes.sort(key=lambda e: e["episode_index"])
    return episodes


def _episode_rows(table, ep: dict, data_file: Path, pa):
    """The rows of episode ``ep`` in ``table``, by frame index; exactly ``ep["length"]`` of them."""
    import pyarrow.compute as pc

    rows = table.filter(pc.equal(table.column("episode_index"), pa.scalar(ep["episode_index"], pa.int64())))
    rows = rows.sort_by("frame_index")
    if rows.num_rows != ep["length"]:
        raise ValueError(f"{data_file}: episode {ep['episode_index']} has {rows.num_rows} rows, but "
                         f"{ep['meta_file']} gives it length {ep['length']}")
    if rows.column("frame_index").to_pylist() != list(range(ep["length"])):
        raise ValueError(f"{data_file}: episode {ep['episode_index']}'s frame_index is not 0 .. {ep['length'] - 1}")
    return rows


def _episode_task(rows, ep: dict, data_file: Path, task_text: dict[int, str]) -> str:
    indices = set(rows.column("task_index").to_pylist())
    if len(indices) != 1:
        raise ValueError(f"{data_file}: episode {ep['episode_index']} has frames of tasks {sorted(indices)}; "
                         "an aed_rl episode has one task")
    index = indices.pop()
    if index not in task_text:
        raise ValueError(f"{data_file}: episode {ep['episode_index']} has task_index {index}, not in {TASKS_PATH}")
    return task_text[index]


def _numbers(rows, name: str) -> np.ndarray:
    """Column ``name`` flattened: a list column's values row after row, or a plain number column as it is."""
    import pyarrow.types as pt

    column = rows.column(name).combine_chunks()
    if pt.is_list(column.type) or pt.is_large_list(column.type) or pt.is_fixed_size_list(column.type):
        column = column.flatten()
    return column.to_numpy(zero_copy_only=False)


def _vectors(rows, name: str, dim: int, data_file: Path) -> np.ndarray:
    """Column ``name`` (``dim`` numbers per row) as ``float32 [T, dim]``."""
    try:
        values = _numbers(rows, name).astype(np.float32)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{data_file}: column {name!r} is {rows.column(name).type}, expected {dim} numbers a row") \
            from err
    if values.size != rows.num_rows * dim:
        raise ValueError(f"{data_file}: column {name!r} holds {values.size} numbers for {rows.num_rows} rows, "
                         f"expected {dim} a row (info.json's shape)")
    return values.reshape(rows.num_rows, dim)


def _decode_video(path: Path, av, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of ``path``: presentation times ``float64 [N]`` (s) and frames ``uint8 [N, 3, size, size]``."""
    if not path.is_file():
        raise ValueError(f"{path}: missing")
    times, frames = [], []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise ValueError(f"{path}: holds no video stream")
            for frame in container.decode(video=0):
                times.append(frame.time)
                frames.append(frame.to_ndarray(width=size, height=size, format="rgb24", interpolation="AREA"))
    except (av.FFmpegError, OSError) as err:
        raise ValueError(f"{path}: unreadable video ({err})") from err
    if not frames:
        raise ValueError(f"{path}: holds no frame")
    order = np.argsort(times, kind="stable")
    return np.asarray(times, dtype=np.float64)[order], np.stack(frames)[order].transpose(0, 3, 1, 2)


def _camera_frames(video: Path, decoded: _OneFileCache, wanted: np.ndarray, fps: float, episode: int) -> np.ndarray:
    """The frames of ``video`` shown at the ``wanted`` times (s into the file), ``uint8 [T, 3, S, S]``."""
    times, frames = decoded.get(video)
    return frames[_nearest_frames(times, wanted, fps, video, episode)]


def _nearest_frames(times: np.ndarray, wanted: np.ndarray, fps: float, video: Path, episode: int) -> np.ndarray:
    """Index of the frame shown at each ``wanted`` time; refused when none lies within half a frame period."""
    right = np.clip(np.searchsorted(times, wanted), 1, len(times) - 1) if len(times) > 1 else np.zeros(
        len(wanted), dtype=np.int64)
    left = np.maximum(right - 1, 0)
    index = np.where(np.abs(times[left] - wanted) <= np.abs(times[right] - wanted), left, right)
    off = np.abs(times[index] - wanted)
    if (bad := np.flatnonzero(off > 0.5 / fps)).size:
        i = int(bad[0])
        raise ValueError(f"{video}: no frame at {wanted[i]:.4f} s (episode {episode}, frame {i}); its frames span "
                         f"{times[0]:.4f} .. {times[-1]:.4f} s at fps {fps}")
    return index


def _preview(value: object) -> str:
    text = json.dumps(value, default=repr)
    return text if len(text) <= 60 else text[:57] + "..."


# ---------------------------------------------------------------------------------------------------------------
# export


def to_lerobot(dataset: DemonstrationDataset | str | Path, dst: str | Path, *, fps: int = 20,
               crf: int = 10) -> Path:
    """Writes ``dataset`` to the new directory ``dst`` in LeRobot's v3 layout (one data file, one MP4 a camera).

    Per step: ``action`` ``float32 [d_f]`` (feature ``names``: ``arm_i`` / ``gripper_i`` from the arm mask),
    ``observation.state`` ``float32 [d_s]``, ``next.success`` ``bool [1]``, the index columns (``timestamp =
    frame_index / fps``), and per camera ``c`` the view ``c`` of ``IMAGE_KEY`` as video feature
    ``observation.images.<c>`` (H.264, yuv420p, ``S x S``); the task is the task's instruction.
    ``meta/info.json`` is written last (atomically), so an interrupted export is no LeRobot dataset.

    Args:
        dataset: a :class:`~aed_rl.data.DemonstrationDataset` or its directory.
        dst: a new (or empty) directory; removed again if the export fails and created it.

    Keyword Args:
        fps: frames per second recorded in ``info.json`` and the videos.
        crf: the H.264 constant rate factor (0 = lossless luma, larger = smaller files).

    Returns:
        ``dst``.

    Raises:
        MissingExtra: pyarrow or PyAV is missing.
        ValueError: ``dst`` is a file or not empty; ``image_size`` is odd (yuv420p needs even sides).
    """
    pa, pq, av = _require_extra("to_lerobot")
    dataset = dataset if isinstance(dataset, DemonstrationDataset) else DemonstrationDataset(dataset)
    dst = Path(dst)
    if not isinstance(fps, int) or fps < 1:
        raise ValueError(f"to_lerobot: fps must be a positive int, got {fps!r}")
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise ValueError(f"{dst}: exists and is not an empty directory; choose a new directory for the export")
    manifest = dataset.manifest
    if manifest.image_size % 2:
        raise ValueError(f"{dataset.path}: image_size {manifest.image_size} is odd; H.264 (yuv420p) needs even sides")
    existed = dst.exists()
    try:
        _export(dataset, dst, fps, crf, pa, pq, av)
    except BaseException:
        if not existed:
            shutil.rmtree(dst, ignore_errors=True)
        raise
    return dst


def _export(dataset: DemonstrationDataset, dst: Path, fps: int, crf: int, pa, pq, av) -> None:
    manifest, steps = dataset.manifest, dataset.steps
    N, S = manifest.num_steps, manifest.image_size
    texts = list(dict.fromkeys(manifest.instructions))  # LeRobot's tasks are unique texts
    task_index = [texts.index(manifest.instructions[t]) for t in range(len(manifest.tasks))]
    lengths = [ep["length"] for ep in manifest.episodes]
    starts = [ep["start"] for ep in manifest.episodes]
    frame_index = np.concatenate([np.arange(n) for n in lengths])
    episode_index = np.repeat(np.arange(len(lengths)), lengths)
    actions = steps.get(ACTION_KEY)[:N].numpy()
    states = steps.get(STATE_KEY)[:N].numpy()

    def vectors(array: np.ndarray):
        return pa.FixedSizeListArray.from_arrays(pa.array(array.reshape(-1), pa.float32()), array.shape[1])

    data = pa.table({
        "action": vectors(actions),
        "observation.state": vectors(states),
        SUCCESS_FEATURE: pa.FixedSizeListArray.from_arrays(  # LeRobot's: the action's outcome where it is kept
            pa.array(steps.get(NEXT_SUCCESS_KEY if manifest.rewards else SUCCESS_KEY)[:N].numpy()), 1),
        **({REWARD_FEATURE: vectors(steps.get(REWARD_KEY)[:N].numpy().reshape(N, 1))} if manifest.rewards else {}),
        "timestamp": pa.array((frame_index / fps).astype(np.float32)),
        "frame_index": pa.array(frame_index, pa.int64()),
        "episode_index": pa.array(episode_index, pa.int64()),
        "index": pa.array(np.arange(N), pa.int64()),
        "task_index": pa.array([task_index[ep["task_id"]] for ep in manifest.episodes for _ in range(ep["length"])],
                               pa.int64()),
    })
    _write_parquet(pq, data, dst / DATA_PATH.format(chunk_index=0, file_index=0))

    keys = [CAMERA_PREFIX + cam for cam in manifest.cameras]
    images = steps.get(IMAGE_KEY)
    for c, key in enumerate(keys):
        _encode_video(av, dst / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
                      images[:N, :, :, c * S:(c + 1) * S], fps, crf)

    episodes = {
        "episode_index": pa.array(range(len(lengths)), pa.int64()),
        "tasks": pa.array([[texts[task_index[ep["task_id"]]]] for ep in manifest.episodes], pa.list_(pa.string())),
        "length": pa.array(lengths, pa.int64()),
        "data/chunk_index": pa.array([0] * len(lengths), pa.int64()),
        "data/file_index": pa.array([0] * len(lengths), pa.int64()),
        "dataset_from_index": pa.array(starts, pa.int64()),
        "dataset_to_index": pa.array([s + n for s, n in zip(starts, lengths)], pa.int64()),
    }
    for key in keys:
        episodes[f"videos/{key}/chunk_index"] = pa.array([0] * len(lengths), pa.int64())
        episodes[f"videos/{key}/file_index"] = pa.array([0] * len(lengths), pa.int64())
        episodes[f"videos/{key}/from_timestamp"] = pa.array([s / fps for s in starts], pa.float64())
        episodes[f"videos/{key}/to_timestamp"] = pa.array([(s + n) / fps for s, n in zip(starts, lengths)],
                                                          pa.float64())
    episodes["meta/episodes/chunk_index"] = pa.array([0] * len(lengths), pa.int64())
    episodes["meta/episodes/file_index"] = pa.array([0] * len(lengths), pa.int64())
    _write_parquet(pq, pa.table(episodes), dst / EPISODES_PATH.format(chunk_index=0, file_index=0))
    _write_parquet(pq, _tasks_table(pa, texts), dst / TASKS_PATH)

    stats = {"action": _stats(actions), "observation.state": _stats(states)}
    write_text_atomic(dst / STATS_PATH, json.dumps(stats, indent=4))
    features = {
        "action": {"dtype": "float32", "shape": [manifest.action_dim],
                   "names": [f"{'arm' if arm else 'gripper'}_{i}" for i, arm in enumerate(manifest.arm_mask)]},
        "observation.state": {"dtype": "float32", "shape": [manifest.state_dim],
                              "names": [f"state_{i}" for i in range(manifest.state_dim)]},
        SUCCESS_FEATURE: {"dtype": "bool", "shape": [1], "names": None},
        **({REWARD_FEATURE: {"dtype": "float32", "shape": [1], "names": None}} if manifest.rewards else {}),
        **{key: {"dtype": "video", "shape": [S, S, 3], "names": ["height", "width", "channels"],
                 "info": {"video.height": S, "video.width": S, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                          "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}
           for key in keys},
        **{name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in _INDEX_FEATURES.items()},
    }
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": None, "total_episodes": len(lengths),
        "total_frames": N, "total_tasks": len(texts), "chunks_size": 1000, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500, "fps": fps, "splits": {"train": f"0:{len(lengths)}"},
        "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features,
    }
    write_text_atomic(dst / INFO_PATH, json.dumps(info, indent=4))  # last: the directory becomes a dataset


def _write_parquet(pq, table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _tasks_table(pa, texts: list[str]):
    """``meta/tasks.parquet`` as pandas writes it: column ``task_index``, the text as the index ``task``."""
    pandas_meta = {
        "index_columns": ["task"], "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={"pandas": json.dumps(pandas_meta)})
    return pa.table({"task_index": list(range(len(texts))), "task": texts}, schema=schema)


def _stats(values: np.ndarray) -> dict:
    """LeRobot's per-feature statistics of ``float [N, d]``."""
    return {"min": values.min(0).tolist(), "max": values.max(0).tolist(), "mean": values.mean(0).tolist(),
            "std": values.std(0).tolist(), "count": [len(values)]}


def _encode_video(av, path: Path, frames: torch.Tensor, fps: int, crf: int) -> None:
    """``frames`` ``uint8 [N, 3, S, S]`` as an H.264 MP4 at ``fps``, frame ``i`` shown at ``i / fps``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames.shape[-1], frames.shape[-2]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(crf)}
        for i, frame in enumerate(frames):
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame.numpy().transpose(1, 2, 0)),
                                                     format="rgb24")
            video_frame.pts = i
            container.mux(stream.encode(video_frame))
        container.mux(stream.encode())
