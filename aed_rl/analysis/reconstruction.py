"""How much of what moves does the frozen video VAE keep? Reconstruction error on moving and static pixels.

Everything the world action model sees of a frame passes through the frozen
VAE's ``R`` latent tokens. A VAE can score a low mean error by drawing the
table and walls, which never change, while blurring the gripper and the objects,
which are a small part of each frame and the part a policy needs. So the error
is split: a pixel is *moving* when it lies far from its task's median frame
(the arm and the objects, whose positions vary within a task) and *static*
otherwise.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from aed_rl.modules.video_vae import ConvVideoVAE, frames_to_float

__all__ = ["ReconstructionErrors", "moving_pixels", "reconstruction_errors", "episode_middles", "plot_reconstructions"]


@dataclass(frozen=True)
class ReconstructionErrors:
    """Mean squared error in ``[-1, 1]`` pixel units over sampled frames.

    Attributes:
        all / moving / static: over every pixel, the moving ones, the static ones.
        moving_fraction: share of the pixels that move.
        frames: frames sampled.
        latent_tokens: the VAE's ``R``.
    """

    all: float
    moving: float
    static: float
    moving_fraction: float
    frames: int
    latent_tokens: int

    def summary(self) -> dict:
        return asdict(self)


def moving_pixels(frames: torch.Tensor, groups: torch.Tensor, medians: dict[int, torch.Tensor],
                  threshold: float = 0.2) -> torch.Tensor:
    """``bool [N, S, W]``: pixels whose largest channel difference to their group's median frame exceeds
    ``threshold``.

    Args:
        frames: ``[N, 3, S, W]`` in ``[-1, 1]``.
        groups: ``int [N]``, each frame's group (task id).
        medians: group -> its median frame ``[3, S, W]``.

    Examples:
        >>> frames = torch.zeros(2, 3, 1, 2); frames[1, 0, 0, 1] = 1.0
        >>> moving_pixels(frames, torch.tensor([0, 0]), {0: torch.zeros(3, 1, 2)}).tolist()
        [[[False, False]], [[False, True]]]
    """
    reference = torch.stack([medians[int(g)] for g in groups])
    return (frames - reference).abs().amax(dim=1) > threshold


@torch.no_grad()
def reconstruction_errors(vae: ConvVideoVAE, frames: torch.Tensor, groups: torch.Tensor, *, samples: int = 512,
                          seed: int = 0, threshold: float = 0.2, batch_size: int = 128) -> ReconstructionErrors:
    """Reconstruct ``samples`` frames drawn with ``seed`` (posterior means) and split the error.

    Args:
        vae: the frozen VAE.
        frames: ``uint8 [N, 3, S, W]``, e.g. a dataset's ``IMAGE_KEY``; the medians use all of them.
        groups: ``int [N]``, the task id of each frame.
    """
    if frames.dim() != 4 or frames.dtype != torch.uint8 or groups.shape != frames.shape[:1]:
        raise ValueError(f"reconstruction_errors: expected uint8 frames [N, 3, S, W] and groups [N], got "
                         f"{frames.dtype} {list(frames.shape)} and {list(groups.shape)}")
    medians = {int(g): frames_to_float(frames[groups == g], vae.image_size).median(dim=0).values
               for g in groups.unique()}
    generator = torch.Generator().manual_seed(seed)
    rows = torch.randperm(len(frames), generator=generator)[:samples]
    squared, moving = [], []
    for chunk in rows.split(batch_size):
        x = frames_to_float(frames[chunk], vae.image_size)
        reconstructed = vae.decode(vae.encode(frames[chunk])) * 2 - 1
        squared.append((reconstructed - x).square().mean(dim=1))
        moving.append(moving_pixels(x, groups[chunk], medians, threshold))
    squared, moving = torch.cat(squared), torch.cat(moving)

    def mean(values: torch.Tensor) -> float:
        return float(values.mean()) if values.numel() else float("nan")

    return ReconstructionErrors(all=mean(squared), moving=mean(squared[moving]), static=mean(squared[~moving]),
                                moving_fraction=float(moving.float().mean()), frames=len(rows),
                                latent_tokens=vae.latent_tokens(frames.shape[-1]))


def episode_middles(episodes: list[dict], count: int = 6) -> torch.Tensor:
    """Rows of the middle steps of ``count`` evenly spaced episodes (a manifest's ``episodes``), where the
    gripper is usually at the object: the frames worth showing.

    Examples:
        >>> episode_middles([{"start": 0, "length": 4}, {"start": 4, "length": 10}, {"start": 14, "length": 2}], 2)
        tensor([ 2, 15])
    """
    middles = torch.tensor([ep["start"] + ep["length"] // 2 for ep in episodes])
    return middles[torch.linspace(0, len(middles) - 1, min(count, len(middles))).long()]


@torch.no_grad()
def plot_reconstructions(vaes: dict[str, ConvVideoVAE], frames: torch.Tensor, path: str | os.PathLike) -> Path:
    """A grid: one row per frame of ``frames`` (``uint8 [n, 3, S, W]``), the frame, then each VAE's reconstruction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = {"frame": frames.float() / 255}
    columns.update({name: vae.decode(vae.encode(frames)) for name, vae in vaes.items()})
    fig, axes = plt.subplots(len(frames), len(columns), figsize=(2.4 * len(columns), 1.3 * len(frames)),
                             squeeze=False)
    for j, (name, images) in enumerate(columns.items()):
        axes[0, j].set_title(name, fontsize=8)
        for i, image in enumerate(images):
            axes[i, j].imshow(image.permute(1, 2, 0).clamp(0, 1).numpy())
            axes[i, j].axis("off")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
