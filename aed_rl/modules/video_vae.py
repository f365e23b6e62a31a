"""A small convolutional video VAE: frames -> patch latents ``z`` (stand-in for Wan2.2's VAE).

Trained on the dataset's frames (:meth:`ConvVideoVAE.loss`), then frozen
(:meth:`ConvVideoVAE.freeze`); its latents are computed once and stored with
the dataset, and the policy encodes live frames with it.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ConvVideoVAE", "frames_to_float"]


def frames_to_float(frames: torch.Tensor, image_size: int) -> torch.Tensor:
    """``uint8 [..., 3, S, W]`` (or float in ``[0, 1]``) -> float ``[..., 3, S, W]`` in ``[-1, 1]``, checked."""
    if not isinstance(frames, torch.Tensor) or frames.ndim < 3 or frames.shape[-3] != 3 or frames.shape[-2] != image_size:
        shape = list(frames.shape) if isinstance(frames, torch.Tensor) else type(frames).__name__
        raise ValueError(f"frames: expected shape [..., 3, {image_size}, W], got {shape}")
    x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
    return x * 2 - 1


def _down(c_in: int, c_out: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 4, stride=2, padding=1), nn.GroupNorm(8, c_out), nn.SiLU())


def _up(c_in: int, c_out: int) -> nn.Module:
    return nn.Sequential(nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1), nn.GroupNorm(8, c_out), nn.SiLU())


class ConvVideoVAE(nn.Module):
    """Per-frame convolutional VAE; each latent pixel is one patch token.

    ``frames [..., 3, S, 2S]`` (two views side by side) -> ``latents [..., R, c_z]``
    with ``R = (S / 2^stages) * (W / 2^stages)``. Loss: ``MSE(x, x_hat) + beta KL``.

    Args:
        image_size: frame height ``S`` (a multiple of ``2**stages``).

    Keyword Args:
        latent_channels: ``c_z``.
        width: channels of the first stage (doubled per stage, capped at 4x).
        stages: stride-2 down-sampling stages.
        kl_weight: ``beta``.

    Examples:
        >>> import torch
        >>> vae = ConvVideoVAE(16, latent_channels=8, width=16, stages=2)
        >>> frames = torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8)
        >>> vae.encode(frames).shape  # R = 4 * 8
        torch.Size([2, 32, 8])
        >>> sorted(vae.loss(frames))
        ['loss', 'loss_kl', 'loss_recon']
    """

    def __init__(self, image_size: int, *, latent_channels: int = 16, width: int = 32, stages: int = 3,
                 kl_weight: float = 1e-4) -> None:
        super().__init__()
        if image_size % 2**stages:
            raise ValueError(f"ConvVideoVAE: image_size={image_size} must be a multiple of 2**stages={2**stages}")
        self.image_size, self.latent_channels, self.stages, self.kl_weight = image_size, latent_channels, stages, kl_weight
        chans = [min(width * 2**i, width * 4) for i in range(stages + 1)]
        self.encoder = nn.Sequential(
            nn.Conv2d(3, chans[0], 3, padding=1), nn.SiLU(),
            *[_down(chans[i], chans[i + 1]) for i in range(stages)],
            nn.Conv2d(chans[-1], 2 * latent_channels, 1),
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(latent_channels, chans[-1], 1), nn.SiLU(),
            *[_up(chans[i + 1], chans[i]) for i in reversed(range(stages))],
            nn.Conv2d(chans[0], 3, 3, padding=1),
        )

    def latent_grid(self, width: int | None = None) -> tuple[int, int]:
        """``(h, w)`` of the latent map for frames ``S x width`` (default ``2S``)."""
        width = 2 * self.image_size if width is None else width
        return self.image_size // 2**self.stages, width // 2**self.stages

    def latent_tokens(self, width: int | None = None) -> int:
        """``R`` for frames ``S x width``."""
        h, w = self.latent_grid(width)
        return h * w

    def _moments(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, tuple[int, ...]]:
        x = frames_to_float(frames, self.image_size)
        lead = x.shape[:-3]
        stats = self.encoder(x.reshape(-1, *x.shape[-3:]))
        mean, logvar = stats.chunk(2, dim=1)
        return mean, logvar.clamp(-20, 10), lead

    @staticmethod
    def _tokens(z: torch.Tensor, lead: tuple[int, ...]) -> torch.Tensor:
        return z.flatten(2).transpose(1, 2).reshape(*lead, -1, z.shape[1])

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """``frames [..., 3, S, W]`` -> posterior-mean latents ``[..., R, c_z]``."""
        mean, _, lead = self._moments(frames)
        return self._tokens(mean, lead)

    def decode(self, latents: torch.Tensor, width: int | None = None) -> torch.Tensor:
        """``latents [..., R, c_z]`` -> frames ``[..., 3, S, W]`` in ``[0, 1]``."""
        h, w = self.latent_grid(width)
        if latents.shape[-2:] != (h * w, self.latent_channels):
            raise ValueError(f"latents: expected shape [..., {h * w}, {self.latent_channels}], got {list(latents.shape)}")
        lead = latents.shape[:-2]
        z = latents.reshape(-1, h, w, self.latent_channels).permute(0, 3, 1, 2)
        x = self.decoder(z)
        return ((x.clamp(-1, 1) + 1) / 2).reshape(*lead, *x.shape[-3:])

    def loss(self, frames: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training terms on a batch of frames: ``loss_recon`` (MSE in ``[-1, 1]``), ``loss_kl``, their sum ``loss``."""
        mean, logvar, _ = self._moments(frames)
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
        target = frames_to_float(frames, self.image_size).reshape(-1, 3, *frames.shape[-2:])
        recon = F.mse_loss(self.decoder(z), target)
        kl = 0.5 * (mean.square() + logvar.exp() - 1 - logvar).mean()
        return {"loss_recon": recon, "loss_kl": kl, "loss": recon + self.kl_weight * kl}

    def freeze(self) -> "ConvVideoVAE":
        """Eval mode, no gradients: the frozen encoder used after training."""
        self.eval()
        self.requires_grad_(False)
        return self
