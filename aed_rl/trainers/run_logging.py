"""Training logs through TorchRL's loggers (``torchrl.record.loggers.get_logger``), the run's ``config.toml`` and
the loss-curve PNG.

``TrainConfig.logger`` picks one of :data:`LOGGERS`, each writing under the run directory and nowhere else:

* ``"csv"`` (default): ``<run_dir>/train/scalars/<name>.csv`` (``step,value`` rows) and the hyperparameters in
  ``<run_dir>/train/texts/hparams0.txt``;
* ``"tensorboard"``: event files under ``<run_dir>/train`` (the ``tensorboard`` package, the ``trackers`` extra);
* ``"wandb"``: an offline Weights & Biases run under ``<run_dir>/wandb/`` (``WANDB_MODE=offline``: nothing is
  sent; ``wandb sync`` uploads it later, if ever), the ``trackers`` extra;
* ``"mlflow"``: MLflow's local file store ``file://<run_dir>/mlruns`` (``metrics/`` and ``params/`` of each run),
  the ``trackers`` extra;
* ``"none"``.

Each sitting of a resumed run is a run of its own for W&B and MLflow; the CSV files go on
(:func:`discard_rows_after`).
"""
from __future__ import annotations

import csv
import importlib.util
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.record.loggers import CSVLogger, Logger, MLFlowLogger, TensorboardLogger, WandbLogger, get_logger

from aed_rl.collectors.video import write_video
from aed_rl.files import write_bytes_atomic, write_text_atomic
from aed_rl.trainers.checkpoint import load_checkpoint
from aed_rl.trainers.overrides import config_to_toml, flat_config

__all__ = ["LOGGERS", "CONFIG_NAME", "check_logger", "make_logger", "close_logger", "log_hparams", "write_config",
           "log_evaluation", "log_video_file", "plot_loss_curve", "discard_rows_after"]

log = logging.getLogger(__name__)

EXPERIMENT = "train"
#: The resolved config of a run, beside its checkpoint (``aed-rl train --config <run_dir>/config.toml``).
CONFIG_NAME = "config.toml"
#: ``TrainConfig.logger`` values -> the packages each needs and how to install them (``""``: nothing to install).
LOGGERS: dict[str, tuple[tuple[str, ...], str]] = {
    "csv": ((), ""),
    "tensorboard": (("tensorboard",), "pip install 'aed-rl[trackers]' (the trackers extra)"),
    "wandb": (("wandb",), "pip install 'aed-rl[trackers]' (the trackers extra)"),
    # TorchRL's MLFlowLogger.log_hparams imports omegaconf whatever it is given
    "mlflow": (("mlflow", "omegaconf"), "pip install 'aed-rl[trackers]' (the trackers extra)"),
    "none": ((), ""),
}


def check_logger(kind: str) -> None:
    """Refuse a ``kind`` whose packages are missing (``ValueError`` naming them and the extra), before a run
    starts rather than after its stages: TorchRL's loggers import their package late."""
    packages, install = LOGGERS[kind]
    missing = [name for name in packages if importlib.util.find_spec(name) is None]
    if missing:
        raise ValueError(f"logger={kind!r} needs the {', '.join(missing)} package(s), not installed: {install}, "
                         f"or use logger='csv'")


def make_logger(kind: str, run_dir: str | Path) -> Logger | None:
    """The TorchRL logger ``kind`` (one of :data:`LOGGERS`) writing under ``run_dir``; ``None`` for ``"none"``.

    W&B runs offline and MLflow into a local file store, both under ``run_dir`` (the module's docstring);
    end it with :func:`close_logger`.
    """
    check_logger(kind)
    run_dir = Path(run_dir).absolute()
    if kind == "none":
        return None
    if kind == "wandb":
        os.environ["WANDB_MODE"] = "offline"  # for every W&B call of this process, not only this run's init
        os.environ.setdefault("WANDB_ERROR_REPORTING", "false")
        import wandb

        logger = get_logger("wandb", str(run_dir), EXPERIMENT, wandb_kwargs={
            "offline": True, "mode": "offline", "project": "aed_rl",
            "settings": wandb.Settings(silent=True, console="off", x_disable_stats=True)})
        log.info("wandb: offline run in %s", logger.experiment.dir.removesuffix("/files"))
        return logger
    if kind == "mlflow":
        os.environ["MLFLOW_ALLOW_FILE_STORE"] = "true"  # MLflow 3.10+ refuses a file store without it
        os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
        logger = get_logger("mlflow", str(run_dir / "mlruns"), EXPERIMENT)
        log.info("mlflow: run %s in %s", logger.experiment.info.run_id, (run_dir / "mlruns").as_uri())
        return logger
    return get_logger(kind, str(run_dir), EXPERIMENT)


def close_logger(logger: Logger | None) -> None:
    """Flush and close ``logger`` (W&B: finish the run; MLflow: end it, so that a next run can start)."""
    if logger is None:
        return
    logger.shutdown()
    if isinstance(logger, MLFlowLogger):
        import mlflow

        mlflow.end_run()


def _hparam(value: Any) -> Any:
    """A config leaf as every logger takes it: numbers, strings and booleans as they are, lists as text."""
    return value if isinstance(value, (bool, int, float, str)) else str(value)


def log_hparams(logger: Logger | None, cfg: Any) -> None:
    """Log the config dataclass ``cfg`` flattened (``{"optim.lr": 1e-4, ...}``) as ``logger``'s hyperparameters;
    a ``None`` field (TOML and MLflow have no null) is left out."""
    if logger is not None:
        logger.log_hparams({key: _hparam(value) for key, value in flat_config(cfg).items() if value is not None})


def log_evaluation(checkpoint: str | Path, summary: dict, state: dict | None = None) -> None:
    """Log an evaluation of ``checkpoint`` (``summary``: :func:`~aed_rl.collectors.evaluate`'s) to the tracker its
    run trained with (its config's ``logger``, under the checkpoint's directory), at the checkpoint's step
    (``state``: the checkpoint as the caller already loaded it; default: loaded here):
    ``eval_success`` (the mean over tasks), ``eval_success_<task>`` and the episodes' videos
    (:func:`log_video_file`). W&B and MLflow log it as a run of its own, like each sitting of a training run;
    ``"none"`` logs nothing. A run directory that cannot be written or a tracker not installed here is a warning,
    not an error: the evaluation's own results are written already."""
    state = load_checkpoint(checkpoint) if state is None else state
    step = int(state["step"])
    metrics = {"eval_success": summary["mean_success_rate"],
               **{f"eval_success_{task}": result["success_rate"] for task, result in summary["tasks"].items()}}
    videos = [Path(record["video"]) for record in summary.get("records", ()) if record.get("video")]
    try:
        logger = make_logger(state.get("config", {}).get("logger", "csv"), Path(checkpoint).parent)
        try:
            if logger is not None:
                logger.log_metrics(metrics, step=step)
                for video in videos:
                    log_video_file(logger, f"eval_video_{video.stem}", video, step)
        finally:
            close_logger(logger)
    except (OSError, ImportError, ValueError) as err:  # a read-only run dir, a tracker not installed here
        log.warning("the evaluation was not logged to %s's tracker: %s", checkpoint, err)


def log_video_file(logger: Logger, name: str, video: str | Path, step: int) -> None:
    """Log the written ``video`` (an ``.mp4`` or ``.gif`` of :func:`~aed_rl.collectors.write_video`) as ``name`` at
    ``step``, the file itself wherever the tracker stores files (no re-encoding, and none of the encoders TorchRL's
    ``log_video`` needs for a tensor):

    * CSV: a copy in ``<run_dir>/train/videos/<name>_<step>.<ext>`` (where TorchRL's CSV logger puts videos);
    * W&B: a ``wandb.Video`` of the file; MLflow: an artifact ``videos/<name>_<step>.<ext>``;
    * TensorBoard: an animated GIF in its images tab (an MP4 is decoded, which needs the ``video`` extra).
    """
    video = Path(video)
    file_name = f"{name}_{step}{video.suffix}"
    if isinstance(logger, CSVLogger):
        write_bytes_atomic(Path(logger.experiment.log_dir) / "videos" / file_name, video.read_bytes())
    elif isinstance(logger, WandbLogger):
        import wandb

        logger.log_metrics({name: wandb.Video(str(video))}, step=step)
    elif isinstance(logger, MLFlowLogger):
        import mlflow

        with tempfile.TemporaryDirectory() as tmp:
            shutil.copyfile(video, Path(tmp) / file_name)
            mlflow.log_artifact(str(Path(tmp) / file_name), "videos")
    elif isinstance(logger, TensorboardLogger):
        from tensorboard.compat.proto.summary_pb2 import Summary

        gif, (height, width) = _as_gif(video)
        image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif)
        logger.experiment._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=name, image=image)]), step)
    else:
        raise ValueError(f"log_video_file: no way to log a video file to {type(logger).__name__}")


def _as_gif(video: Path) -> tuple[bytes, tuple[int, int]]:
    """``(GIF bytes, (height, width))`` of ``video``: a GIF as it is, an MP4 decoded and encoded as a GIF."""
    from PIL import Image

    if video.suffix == ".gif":
        with Image.open(video) as gif:
            return video.read_bytes(), (gif.height, gif.width)
    import imageio.v2 as imageio

    frames = torch.from_numpy(np.stack(imageio.mimread(video, memtest=False))).permute(0, 3, 1, 2)
    with tempfile.TemporaryDirectory() as tmp:
        return write_video(frames, Path(tmp) / "video.gif", fmt="gif").read_bytes(), tuple(frames.shape[-2:])


def write_config(cfg: Any, run_dir: str | Path) -> Path:
    """Write ``cfg`` as ``<run_dir>/config.toml`` (atomically), which ``aed-rl train --config`` reloads to ``cfg``."""
    header = "# The resolved config of this run: `aed-rl train --config config.toml` reloads it.\n"
    return write_text_atomic(Path(run_dir) / CONFIG_NAME, header + config_to_toml(cfg))


def _read_scalar(path: Path) -> tuple[list[int], list[float]]:
    steps, values = [], []
    with path.open() as f:
        for row in csv.reader(f):
            if len(row) == 2:
                steps.append(int(float(row[0])))
                values.append(float(row[1]))
    return steps, values


def plot_loss_curve(run_dir: str | Path, out: str | Path, names: tuple[str, ...] = ("loss",)) -> Path | None:
    """Plot the CSV logger's ``names`` scalars (a resumed run's rows included) to ``out`` (PNG).

    Returns ``None`` when no CSV scalars were logged (e.g. TensorBoard or no logger).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scalars = Path(run_dir) / EXPERIMENT / "scalars"
    series = {n: _read_scalar(scalars / f"{n}.csv") for n in names if (scalars / f"{n}.csv").is_file()}
    if not series:
        return None
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, (steps, values) in series.items():
        ax.plot(steps, values, label=name, linewidth=1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def discard_rows_after(run_dir: str | Path, step: int) -> None:
    """Drop the CSV logger's rows past ``step`` (and an unfinished last line) from every scalar file of ``run_dir``,
    each rewritten atomically: a run killed after its last checkpoint logged them, and resuming from the
    checkpoint at ``step`` (0: starting afresh) logs them again."""
    for path in sorted((Path(run_dir) / EXPERIMENT / "scalars").glob("*.csv")):
        lines = path.read_text().splitlines(keepends=True)
        kept = [line for line in lines if line.endswith("\n") and int(line.split(",", 1)[0]) <= step]
        if kept != lines:
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_text("".join(kept))
            os.replace(tmp, path)
