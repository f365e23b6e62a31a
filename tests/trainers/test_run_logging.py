"""Training logs through TorchRL's loggers: CSV (default), TensorBoard, W&B offline and MLflow's local file store,
each read back from the files the tool writes; evaluations and their videos; the run's ``config.toml``; a logger whose package is missing refused up front."""
import glob
import importlib.util
import io
import json
import shutil
import struct
import time
from pathlib import Path

import pytest
import torch

from aed_rl.trainers import RunRefused, TrainConfig, load_config, train
from aed_rl.trainers import run_logging
from aed_rl.trainers.run_logging import log_evaluation
from aed_rl.trainers.overrides import config_to_toml, flat_config

LOGGED = ("loss", "grad_norm", "lr", "samples_per_second")


def test_config_toml_reloads_to_the_same_config(tmp_path):
    cfg = load_config(TrainConfig, None, ["preset=tiny", "model.layers=1", "model.prefix=aed", 'run_dir=a "b"\\c\u00e9',
                                          "loss.interval_sampler=fixed", "loss.fixed_span=3", "optim.final_lr=1e-6",
                                          "optim.betas=[0.8, 0.9]"])
    path = tmp_path / "config.toml"
    path.write_text(config_to_toml(cfg))
    assert load_config(TrainConfig, path) == cfg
    path.write_text(config_to_toml(TrainConfig()))  # fixed_span=None is left out, and reloads as its default
    assert "fixed_span" not in path.read_text() and load_config(TrainConfig, path) == TrainConfig()


def test_csv_run_writes_its_config_and_hparams_beside_the_scalars(tmp_path, tiny_dataset, tiny_config):
    cfg = tiny_config("model.layers=1")
    train(cfg)
    run = tmp_path / "run"
    assert load_config(TrainConfig, run / run_logging.CONFIG_NAME) == cfg
    assert {f"{name}.csv" for name in LOGGED} <= {p.name for p in (run / "train" / "scalars").iterdir()}
    assert (run / "train" / "scalars" / "loss.csv").read_text().count("\n") == 3  # steps 2, 4, 6
    hparams = (run / "train" / "texts" / "hparams0.txt").read_text()
    assert "optim.lr: 0.0001" in hparams and "model.layers: 1" in hparams and "optim.betas: [0.9, 0.95]" in hparams


def _wandb_records(path: Path):
    """The protobuf records of a W&B ``.wandb`` file (a LevelDB-style log: a 7-byte header, then 32 KiB blocks of
    records each with a 7-byte ``crc, length, type`` header; type 1 a whole record, 2/3/4 its first/middle/last
    part)."""
    from wandb.proto import wandb_internal_pb2

    data, block, pos, parts = path.read_bytes(), 32768, 7, b""
    assert data[:4] == b":W&B"
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a header is padding
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if pos + 7 + length > len(data):  # still being written (the test polls the file): the rest comes later
            return
        body, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        parts = body if kind in (1, 2) else parts + body
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(parts)
            yield record


def test_wandb_logs_offline_under_the_run_dir(tmp_path, tiny_dataset, tiny_config, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "online")  # the run turns it offline; monkeypatch then restores the variables
    monkeypatch.setenv("WANDB_ERROR_REPORTING", "false")
    cfg = tiny_config("logger=wandb")
    result = train(cfg)
    runs = glob.glob(str(tmp_path / "run" / "wandb" / "offline-run-*" / "run-*.wandb"))
    assert len(runs) == 1  # offline: the run is a local file, nothing synced
    deadline = time.monotonic() + 30  # W&B's service writes the file behind the run: wait for its exit record
    while not any(r.WhichOneof("record_type") == "exit" for r in _wandb_records(Path(runs[0]))):
        assert time.monotonic() < deadline, "the offline run was never finished"
        time.sleep(0.2)
    history, config = {}, {}
    for record in _wandb_records(Path(runs[0])):
        kind = record.WhichOneof("record_type")
        if kind == "history":
            row = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item}
            history[row["step"]] = row
        elif kind == "config":
            config.update({item.key: json.loads(item.value_json) for item in record.config.update})
    assert sorted(history) == [2, 4, 6] and all(set(LOGGED) <= set(row) for row in history.values())
    assert history[6]["loss"] == pytest.approx(result.losses[-1])
    assert config["optim.lr"] == 1e-4 and config["preset"] == "tiny" and config["logger"] == "wandb"


def test_mlflow_logs_into_a_file_store_under_the_run_dir(tmp_path, tiny_dataset, tiny_config, monkeypatch):
    pytest.importorskip("mlflow")
    for name in ("MLFLOW_ALLOW_FILE_STORE", "MLFLOW_DISABLE_TELEMETRY"):  # the run sets them; restored afterwards
        monkeypatch.setenv(name, "true")
    cfg = tiny_config("logger=mlflow")
    result = train(cfg)
    runs = [p for p in (tmp_path / "run" / "mlruns").glob("*/*") if (p / "metrics").is_dir()]
    assert len(runs) == 1
    metrics, params = runs[0] / "metrics", runs[0] / "params"
    assert set(LOGGED) <= {p.name for p in metrics.iterdir()}
    rows = [line.split() for line in (metrics / "loss").read_text().splitlines()]  # timestamp value step
    assert [int(step) for _, _, step in rows] == [2, 4, 6]
    assert float(rows[-1][1]) == pytest.approx(result.losses[-1])
    assert (params / "optim.lr").read_text() == "0.0001" and (params / "preset").read_text() == "tiny"
    assert len(list(params.iterdir())) == len([v for v in flat_config(cfg).values() if v is not None])
    train(cfg.replace(run_dir=str(tmp_path / "again")))  # the first run was ended: a second one starts


def test_a_logger_without_its_package_is_refused_before_any_stage(tmp_path, tiny_dataset, tiny_config, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mlflow" else real(name, *a))
    with pytest.raises(RunRefused, match=r"logger='mlflow' needs the mlflow package.*trackers"):
        train(tiny_config("logger=mlflow"))
    assert not (tmp_path / "ds" / "cache").exists() and not (tmp_path / "run" / run_logging.CONFIG_NAME).exists()


def test_an_evaluation_is_logged_to_the_runs_tracker_at_its_step(tmp_path, tiny_dataset, tiny_config, caplog):
    summary = {"mean_success_rate": 0.75, "tasks": {"reach-v3": {"success_rate": 0.5}, "push-v3": {"success_rate": 1.0}}}
    checkpoint = train(tiny_config()).checkpoint  # csv, 6 steps
    log_evaluation(checkpoint, summary)
    scalars = tmp_path / "run" / "train" / "scalars"
    assert (scalars / "eval_success.csv").read_text().split() == ["6,0.75"]
    assert (scalars / "eval_success_push-v3.csv").read_text().split() == ["6,1.0"]
    other = train(tiny_config("logger=mlflow", run_dir=str(tmp_path / "ml"))).checkpoint
    log_evaluation(other, summary)
    runs = [p for p in (tmp_path / "ml" / "mlruns").glob("*/*") if (p / "metrics" / "eval_success").exists()]
    assert len(runs) == 1  # a run of its own, beside the training run
    assert (runs[0] / "metrics" / "eval_success").read_text().split()[1:] == ["0.75", "6"]  # timestamp value step
    shutil.rmtree(tmp_path / "run" / "train")
    (tmp_path / "run" / "train").write_text("")  # where the CSV logger cannot write: a warning, the results stand
    log_evaluation(checkpoint, summary)
    assert f"the evaluation was not logged to {checkpoint}'s tracker" in caplog.text


def _tensorboard_events(run_dir: Path):
    """Every event of the TensorBoard files under ``run_dir`` (``add_hparams`` writes its own sub-directory), as
    written (TensorBoard's own loader turns images into tensors on reading)."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event

    for path in sorted(run_dir.rglob("events.out.tfevents.*")):
        yield from (Event.FromString(record) for record in RawEventFileLoader(str(path)).Load())


def test_tensorboard_logs_scalars_and_hparams_under_the_run_dir(tmp_path, tiny_dataset, tiny_config):
    pytest.importorskip("tensorboard")
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

    result = train(tiny_config("logger=tensorboard"))
    scalars, hparams = {}, {}
    for event in _tensorboard_events(tmp_path / "run" / "train"):
        for value in event.summary.value:
            if value.metadata.plugin_data.plugin_name == "hparams":
                data = HParamsPluginData.FromString(value.metadata.plugin_data.content)
                for key, hparam in data.session_start_info.hparams.items():
                    hparams[key] = hparam.WhichOneof("kind") and getattr(hparam, hparam.WhichOneof("kind"))
            elif value.HasField("simple_value") or value.HasField("tensor"):
                number = value.simple_value if value.HasField("simple_value") else value.tensor.float_val[0]
                scalars.setdefault(value.tag, {})[event.step] = number
    assert set(LOGGED) <= set(scalars) and sorted(scalars["loss"]) == [2, 4, 6]
    assert scalars["loss"][6] == pytest.approx(result.losses[-1], rel=1e-6)  # float32 in the event file
    assert hparams["optim.lr"] == pytest.approx(1e-4) and hparams["preset"] == "tiny"
    assert hparams["optim.betas"] == "[0.9, 0.95]"  # a list as its text


@pytest.mark.parametrize("kind", ["csv", "tensorboard", "wandb", "mlflow"])
def test_an_evaluations_videos_go_to_the_runs_tracker(tmp_path, tiny_dataset, tiny_config, monkeypatch, kind):
    """Each tracker gets the written files at the checkpoint's step: the GIF as it is, the MP4 as it is (or, for
    TensorBoard, which shows no MP4, decoded into a GIF of the same frames)."""
    pytest.importorskip({"csv": "csv", "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}[kind])
    from PIL import Image

    from aed_rl.collectors.video import video_format, write_video

    if video_format() != "mp4":
        pytest.skip("the mp4 half needs the video extra")
    for name in ("MLFLOW_ALLOW_FILE_STORE", "MLFLOW_DISABLE_TELEMETRY", "WANDB_MODE", "WANDB_ERROR_REPORTING"):
        monkeypatch.setenv(name, "true" if name.startswith("MLFLOW") else "offline")  # restored afterwards
    frames = torch.randint(0, 256, (5, 3, 16, 32), dtype=torch.uint8)
    gif = write_video(frames, tmp_path / "eval" / "reach-v3_episode000", fmt="gif")
    mp4 = write_video(frames, tmp_path / "eval" / "push-v3_episode000", fmt="mp4")
    summary = {"mean_success_rate": 0.5, "tasks": {"reach-v3": {"success_rate": 1.0}, "push-v3": {"success_rate": 0.0}},
               "records": [{"video": str(gif)}, {"video": None}, {"video": str(mp4)}]}
    checkpoint = train(tiny_config(f"logger={kind}")).checkpoint  # 6 steps
    log_evaluation(checkpoint, summary)
    run = tmp_path / "run"
    if kind == "csv":
        videos = run / "train" / "videos"
        assert (videos / "eval_video_reach-v3_episode000_6.gif").read_bytes() == gif.read_bytes()
        assert (videos / "eval_video_push-v3_episode000_6.mp4").read_bytes() == mp4.read_bytes()
    elif kind == "mlflow":
        artifacts = {p.name: p for p in (run / "mlruns").glob("**/artifacts/videos/*")}  # TorchRL: <run id>/artifacts
        assert artifacts["eval_video_reach-v3_episode000_6.gif"].read_bytes() == gif.read_bytes()
        assert artifacts["eval_video_push-v3_episode000_6.mp4"].read_bytes() == mp4.read_bytes()
    elif kind == "wandb":
        media = sorted(run.glob("wandb/offline-run-*/files/media/videos/*"))
        assert sorted(p.suffix for p in media) == [".gif", ".mp4"]
        assert {p.read_bytes() for p in media} == {gif.read_bytes(), mp4.read_bytes()}
    else:
        images = {value.tag: (event.step, value.image) for event in _tensorboard_events(run / "train")
                  for value in event.summary.value if value.HasField("image")}
        step, image = images["eval_video_reach-v3_episode000"]
        assert step == 6 and image.encoded_image_string == gif.read_bytes() and (image.height, image.width) == (16, 32)
        step, image = images["eval_video_push-v3_episode000"]
        with Image.open(io.BytesIO(image.encoded_image_string)) as decoded:
            assert step == 6 and decoded.format == "GIF" and decoded.n_frames == 5 and decoded.size == (32, 16)
