"""``FlatObservation``: the baselines' inputs as one vector, for TorchRL's ACT and diffusion policies."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from aed_rl import keys as K
from aed_rl.modules._checks import check_shape, get_input

__all__ = ["FlatObservation"]


class FlatObservation(TensorDictModuleBase):
    """``[latents.flatten() ; state ; text.flatten()]``: ``[B, R c_z + d_s + T_c d_c]``.

    TorchRL's ``ACTModel`` and ``DiffusionActor`` read one flat observation;
    this is it, built from the same cached features the AED model reads (the
    current frame's frozen VAE latents, the min-max normalised state, the
    instruction embedding), flattened without loss so nothing the others see
    is pooled away. :meth:`unflatten` inverts it.

    Keyword Args:
        latent_tokens: ``R``. latent_channels: ``c_z``. state_dim: ``d_s``.
        text_tokens: ``T_c``. text_dim: ``d_c``.
        latent_key, state_key, instruction_key: inputs. out_key: where the vector goes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys as K
        >>> flat = FlatObservation(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=4)
        >>> td = TensorDict({K.CURRENT_LATENT_KEY: torch.randn(2, 6, 8), K.STATE_KEY: torch.randn(2, 5),
        ...     K.INSTRUCTION_EMBEDDING_KEY: torch.randn(2, 3, 4)}, batch_size=[2])
        >>> vector = flat(td)[K.FLAT_OBSERVATION_KEY]
        >>> vector.shape, flat.dim
        (torch.Size([2, 65]), 65)
        >>> torch.equal(flat.unflatten(vector)[0], td[K.CURRENT_LATENT_KEY])
        True
    """

    def __init__(self, *, latent_tokens: int, latent_channels: int, state_dim: int, text_tokens: int, text_dim: int,
                 latent_key: NestedKey = K.CURRENT_LATENT_KEY, state_key: NestedKey = K.STATE_KEY,
                 instruction_key: NestedKey = K.INSTRUCTION_EMBEDDING_KEY,
                 out_key: NestedKey = K.FLAT_OBSERVATION_KEY) -> None:
        super().__init__()
        self.latent_shape = (latent_tokens, latent_channels)
        self.state_dim = state_dim
        self.text_shape = (text_tokens, text_dim)
        self.sizes = [latent_tokens * latent_channels, state_dim, text_tokens * text_dim]
        self.in_keys = [latent_key, state_key, instruction_key]
        self.out_keys = [out_key]

    @property
    def dim(self) -> int:
        """Length of the vector."""
        return sum(self.sizes)

    def unflatten(self, vector: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``[*B, dim]`` -> ``(latents [*B, R, c_z], state [*B, d_s], text [*B, T_c, d_c])``."""
        check_shape("flat observation", vector, (*("*",) * (vector.ndim - 1), self.dim))
        latents, state, text = vector.split(self.sizes, dim=-1)
        return latents.unflatten(-1, self.latent_shape), state, text.unflatten(-1, self.text_shape)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent_key, state_key, text_key = self.in_keys
        latents = get_input(tensordict, latent_key, ("B", *self.latent_shape))
        batch = latents.shape[0]
        state = get_input(tensordict, state_key, (batch, self.state_dim))
        text = get_input(tensordict, text_key, (batch, *self.text_shape))
        tensordict.set(self.out_keys[0], torch.cat([latents.flatten(1), state, text.flatten(1)], dim=-1))
        return tensordict
