"""Adapter: a Hugging Face ``transformers`` vision backbone (e.g. DINOv2) as a frozen ``F``.

Needs the ``[hf]`` extra. Weights are loaded from a local directory only
(``local_files_only=True``): nothing is downloaded at run time.
"""
from __future__ import annotations

import os

import torch
import torch.nn.functional as F
from torch import nn

from aed_rl.modules.target_encoder import FrozenImageEncoder

__all__ = ["HFVisionEncoder"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class HFVisionEncoder(FrozenImageEncoder):
    """Patch tokens of a ``transformers`` vision model: ``[..., 3, S, W] -> [..., B_z, hidden_size]``.

    Frames are scaled to ``[0, 1]``, resized to ``resolution x (resolution * W / S)``
    (rounded to the patch size), normalised, and the model's
    ``last_hidden_state`` is returned without its prefix tokens (CLS and any
    register tokens).

    Args:
        model: a local directory for ``AutoModel.from_pretrained`` or a built model.

    Keyword Args:
        resolution: input height (defaults to ``config.image_size``).
        mean, std: pixel normalisation (ImageNet by default).

    Examples:
        >>> import torch
        >>> from transformers import Dinov2Config, Dinov2Model
        >>> cfg = Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
        ...                    intermediate_size=64, image_size=28, patch_size=14)
        >>> enc = HFVisionEncoder(Dinov2Model(cfg))
        >>> enc(torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8)).shape  # 2 x 4 patches
        torch.Size([2, 8, 32])
    """

    def __init__(self, model: str | os.PathLike | nn.Module, *, resolution: int | None = None,
                 mean: tuple[float, ...] = _IMAGENET_MEAN, std: tuple[float, ...] = _IMAGENET_STD) -> None:
        super().__init__()
        if not isinstance(model, nn.Module):
            from transformers import AutoModel

            model = AutoModel.from_pretrained(os.fspath(model), local_files_only=True)
        config = model.config
        self.model = model.eval().requires_grad_(False)
        self.patch_size = int(getattr(config, "patch_size", 14))
        self.resolution = int(resolution or getattr(config, "image_size", 224))
        self.prefix_tokens = 1 + int(getattr(config, "num_register_tokens", 0) or 0)
        self.feature_dim = int(config.hidden_size)
        self.register_buffer("mean", torch.tensor(mean).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(3, 1, 1), persistent=False)

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        p = self.patch_size
        height = max(p, round(self.resolution / p) * p)
        width = max(p, round(self.resolution * x.shape[-1] / x.shape[-2] / p) * p)
        x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=True)
        hidden = self.model(pixel_values=(x - self.mean) / self.std).last_hidden_state
        return hidden[:, self.prefix_tokens :]
