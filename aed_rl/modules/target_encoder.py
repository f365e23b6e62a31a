"""Frozen image encoders ``F`` that give the MT loss its targets ``h = F(o)`` (paper Eq. 7).

The paper uses LingBot-Vision or DINOv3; none can be downloaded here, so
``F`` is a small interface with offline defaults: a frozen random
convolutional encoder, the frozen video VAE's encoder, or a Hugging Face
vision backbone from a local path (:class:`~aed_rl.modules.hf_vision.HFVisionEncoder`).
Their features are computed once and stored with the dataset.
"""
from __future__ import annotations

import torch
from torch import nn

from aed_rl.modules.video_vae import ConvVideoVAE, frames_to_float

__all__ = ["FrozenImageEncoder", "ConvTargetEncoder", "VAETargetEncoder"]


class FrozenImageEncoder(nn.Module):
    """Interface: ``frames uint8 [..., 3, S, W]`` -> features ``[..., B_z, d_z]``, never trained.

    Subclasses set :attr:`feature_dim` (``d_z``) and implement :meth:`features`
    on a flat batch ``[N, 3, S, W]``.
    """

    feature_dim: int

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def train(self, mode: bool = True) -> "FrozenImageEncoder":
        return super().train(False)  # always eval: a frozen target

    @torch.no_grad()
    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """``[..., 3, S, W]`` -> ``[..., B_z, d_z]``."""
        if not isinstance(frames, torch.Tensor) or frames.ndim < 4 or frames.shape[-3] != 3:
            shape = list(frames.shape) if isinstance(frames, torch.Tensor) else type(frames).__name__
            raise ValueError(f"frames: expected shape [..., 3, S, W], got {shape}")
        lead = frames.shape[:-3]
        out = self.features(frames.reshape(-1, *frames.shape[-3:]))
        return out.reshape(*lead, *out.shape[-2:])


class ConvTargetEncoder(FrozenImageEncoder):
    """A frozen, randomly initialised conv net (fixed seed): a cheap offline ``F``.

    Random conv features keep spatial layout and appearance, which is what a
    feature *difference* ``h_{t'+Delta} - h_{t'}`` needs to show motion.

    Args:
        image_size: frame height ``S``.

    Keyword Args:
        feature_dim: ``d_z``. stages: stride-2 stages (``B_z = S W / 4^stages``). seed: init seed.

    Examples:
        >>> import torch
        >>> enc = ConvTargetEncoder(16, feature_dim=24, stages=2)
        >>> enc(torch.randint(0, 256, (2, 3, 3, 16, 32), dtype=torch.uint8)).shape
        torch.Size([2, 3, 32, 24])
    """

    def __init__(self, image_size: int, *, feature_dim: int = 64, stages: int = 3, seed: int = 0) -> None:
        super().__init__()
        self.image_size, self.feature_dim = image_size, feature_dim
        g = torch.Generator().manual_seed(seed)
        layers, c = [], 3
        for i in range(stages):
            c_out = feature_dim if i == stages - 1 else min(32 * 2**i, feature_dim)
            layers += [nn.Conv2d(c, c_out, 4, stride=2, padding=1), nn.GELU()]
            c = c_out
        self.net = nn.Sequential(*layers[:-1])
        for p in self.net.parameters():
            with torch.no_grad():
                p.copy_(torch.randn(p.shape, generator=g) * (2.0 / max(p[0].numel(), 1)) ** 0.5 if p.ndim > 1 else 0.0)
        self.requires_grad_(False)

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        return self.net(frames_to_float(frames, self.image_size)).flatten(2).transpose(1, 2)


class VAETargetEncoder(FrozenImageEncoder):
    """The frozen video VAE's posterior mean as ``F`` (``d_z = c_z``).

    Examples:
        >>> import torch
        >>> enc = VAETargetEncoder(ConvVideoVAE(16, latent_channels=8, width=16, stages=2))
        >>> enc(torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8)).shape
        torch.Size([2, 32, 8])
    """

    def __init__(self, vae: ConvVideoVAE) -> None:
        super().__init__()
        self.vae = vae.freeze()
        self.feature_dim = vae.latent_channels

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        return self.vae.encode(frames)
