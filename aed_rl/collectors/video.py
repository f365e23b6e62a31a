"""Rollout frames -> an MP4 (or a GIF where no ffmpeg is installed), written atomically.

MP4 needs the ``[video]`` extra (``imageio`` with the ``imageio-ffmpeg``
binary); without it the frames go to a GIF through Pillow. The frames are
the env's ``IMAGE_KEY`` images, so both camera views appear side by side.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch

__all__ = ["write_video", "video_format"]


def video_format() -> str:
    """``"mp4"`` when ``imageio`` and ``imageio-ffmpeg`` are installed, else ``"gif"``.

    Examples:
        >>> video_format() in ("mp4", "gif")
        True
    """
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return "gif"
    return "mp4"


def _to_hwc(frames: torch.Tensor | np.ndarray) -> np.ndarray:
    frames = frames.numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
    if frames.ndim != 4 or frames.shape[1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"write_video: frames: expected uint8 [T >= 1, 3, S, W], got {frames.dtype} "
                         f"{list(frames.shape)}")
    hwc = frames.transpose(0, 2, 3, 1)
    # H.264 in yuv420p needs even sides: pad with black.
    pad_h, pad_w = hwc.shape[1] % 2, hwc.shape[2] % 2
    return np.pad(hwc, ((0, 0), (0, pad_h), (0, pad_w), (0, 0))) if pad_h or pad_w else np.ascontiguousarray(hwc)


def write_video(frames: torch.Tensor | np.ndarray, path: str | os.PathLike, *, fps: int = 20,
                scale: int = 1, fmt: str | None = None) -> Path:
    """Write ``frames`` to ``path`` with the suffix of the chosen format; returns the written path.

    Args:
        frames: ``uint8 [T, 3, S, W]`` (the env's image, e.g. two ``S x S`` views side by side).
        path: target file; its suffix is replaced by ``.mp4`` or ``.gif``.

    Keyword Args:
        fps: frames per second.
        scale: integer upscaling of each frame (nearest neighbour; small renders are hard to see).
        fmt: ``"mp4"`` or ``"gif"`` (default :func:`video_format`).

    The file is written next to the target under a temporary name, then
    renamed: a reader never sees a half-written video.

    Examples:
        >>> import tempfile, torch
        >>> frames = torch.randint(0, 256, (5, 3, 16, 32), dtype=torch.uint8)
        >>> out = write_video(frames, tempfile.mkdtemp() + "/episode.mp4", fmt="gif")
        >>> out.suffix, out.stat().st_size > 0
        ('.gif', True)
    """
    fmt = video_format() if fmt is None else fmt
    if fmt not in ("mp4", "gif"):
        raise ValueError(f"write_video: fmt must be 'mp4' or 'gif', got {fmt!r}")
    if not isinstance(scale, int) or scale < 1:
        raise ValueError(f"write_video: scale must be a positive int, got {scale!r}")
    hwc = _to_hwc(frames)
    if scale > 1:
        hwc = hwc.repeat(scale, axis=1).repeat(scale, axis=2)
    target = Path(path).with_suffix(f".{fmt}")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.stem}.", suffix=f".{fmt}")
    os.close(fd)
    try:
        if fmt == "mp4":
            import imageio.v2 as imageio

            imageio.mimwrite(tmp, list(hwc), format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1,
                             pixelformat="yuv420p", quality=8)
        else:
            from PIL import Image

            images = [Image.fromarray(frame) for frame in hwc]
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                           duration=max(1, round(1000 / fps)), loop=0)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target
