"""``ChunkCritic``: the value of executing an action chunk from an observation, for acting and fine-tuning
from reward (Q-chunking, Li, Zhou & Levine 2025; best-of-N selection as in IDQL, Hansen-Estruch et al. 2023).

One transition of the critic is one executed chunk: from observation ``o_t`` the first ``n`` actions of a
chunk run, ``Q(o_t, a_{t:t+n}) ~ sum_{i<n} gamma^i r_{t+i} + gamma^n V(o_{t+n})``.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from aed_rl import keys as K
from aed_rl.modules._checks import check_positive_int, check_shape, get_input

__all__ = ["ChunkCritic", "ObservationValue"]


def _member(in_dim: int, hidden: int) -> nn.Sequential:
    """One ensemble member: two LayerNorm'd hidden layers (the LayerNorm keeps TD targets from diverging,
    as in RLPD, Ball et al. 2023), one value out."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.GELU(),
                         nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.GELU(), nn.Linear(hidden, 1))


class ChunkCritic(TensorDictModuleBase):
    """``Q_e(o, a_{:n})`` for ``e < E``: an ensemble of MLPs on the observation and the executed chunk.

    The observation is what the policy is conditioned on, as the frozen stages cache it: the current
    frame's VAE latents ``[R, c_z]``, the normalised state ``[d_s]`` and the instruction embedding
    ``[T_c, d_c]``, flattened (as :class:`~aed_rl.modules.FlatObservation` flattens them) and
    layer-normalised; the chunk enters as its first ``n`` (executed) normalised actions, flattened.

    Keyword Args:
        latent_tokens: ``R``. latent_channels: ``c_z``. state_dim: ``d_s``. text_tokens: ``T_c``.
        text_dim: ``d_c``. action_dim: ``d_f``. chunk_steps: ``n``, the actions executed per chunk.
        hidden: width of each member. ensemble: ``E``.
        latent_key: the current latents ``[B, R, c_z]``; when absent, the last frame of ``history_key``
            (``[B, V+1, R, c_z]``, what the AED model reads) is taken. state_key, instruction_key,
            chunk_key: the other inputs (the chunk ``[B, H >= n, d_f]``). out_key: ``[B, E]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys as K
        >>> critic = ChunkCritic(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=4,
        ...                      action_dim=4, chunk_steps=2, hidden=32, ensemble=3)
        >>> td = TensorDict({K.CURRENT_LATENT_KEY: torch.randn(2, 6, 8), K.STATE_KEY: torch.randn(2, 5),
        ...     K.INSTRUCTION_EMBEDDING_KEY: torch.randn(2, 3, 4), K.ACTION_CHUNK_KEY: torch.randn(2, 8, 4)},
        ...     batch_size=[2])
        >>> critic(td)[K.CHUNK_VALUE_KEY].shape
        torch.Size([2, 3])
    """

    def __init__(self, *, latent_tokens: int, latent_channels: int, state_dim: int, text_tokens: int, text_dim: int,
                 action_dim: int, chunk_steps: int, hidden: int = 256, ensemble: int = 2,
                 latent_key: NestedKey = K.CURRENT_LATENT_KEY, history_key: NestedKey = K.HISTORY_LATENT_KEY,
                 state_key: NestedKey = K.STATE_KEY, instruction_key: NestedKey = K.INSTRUCTION_EMBEDDING_KEY,
                 chunk_key: NestedKey = K.ACTION_CHUNK_KEY, out_key: NestedKey = K.CHUNK_VALUE_KEY) -> None:
        super().__init__()
        for name, value in (("chunk_steps", chunk_steps), ("hidden", hidden), ("ensemble", ensemble)):
            check_positive_int("ChunkCritic", name, value)
        self.latent_shape, self.state_dim, self.text_shape = (latent_tokens, latent_channels), state_dim, \
            (text_tokens, text_dim)
        self.action_dim, self.chunk_steps = action_dim, chunk_steps
        self.observation_dim = latent_tokens * latent_channels + state_dim + text_tokens * text_dim
        self.observation_norm = nn.LayerNorm(self.observation_dim)
        self.members = nn.ModuleList(_member(self.observation_dim + chunk_steps * action_dim, hidden)
                                     for _ in range(ensemble))
        self.latent_key, self.history_key = latent_key, history_key
        self.in_keys = [latent_key, state_key, instruction_key, chunk_key]
        self.out_keys = [out_key]

    @property
    def ensemble(self) -> int:
        return len(self.members)

    def observe(self, latent: torch.Tensor, state: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """The normalised observation vector ``[*B, D]`` of ``latent [*B, R, c_z]``, ``state [*B, d_s]``,
        ``text [*B, T_c, d_c]``."""
        return self.observation_norm(torch.cat([latent.flatten(-2), state, text.flatten(-2)], dim=-1))

    def value(self, observation: torch.Tensor, chunk: torch.Tensor) -> torch.Tensor:
        """``[*B, E]``: each member's value of ``chunk [*B, H >= n, d_f]`` (its first ``n`` actions) from
        ``observation [*B, D]`` (:meth:`observe`); leading dims broadcast (``[B, 1, D]`` against ``[B, N, H, d_f]``
        scores ``N`` chunks per observation)."""
        check_shape("ChunkCritic chunk", chunk, (*("*",) * (chunk.ndim - 2), "H", self.action_dim))
        if chunk.shape[-2] < self.chunk_steps:
            raise ValueError(f"ChunkCritic: the chunk has {chunk.shape[-2]} actions, fewer than the "
                             f"chunk_steps={self.chunk_steps} it scores")
        executed = chunk[..., : self.chunk_steps, :].flatten(-2)
        observation = observation.expand(*executed.shape[:-1], -1)
        inputs = torch.cat([observation, executed], dim=-1)
        return torch.cat([member(inputs) for member in self.members], dim=-1)

    def read_observation(self, tensordict: TensorDictBase) -> torch.Tensor:
        """:meth:`observe` of ``tensordict``'s inputs ``[B, D]`` (see the class docstring for the keys)."""
        latent_key, state_key, text_key, _ = self.in_keys
        latent = tensordict.get(latent_key, None)
        if latent is None:
            history = tensordict.get(self.history_key, None)
            if history is None:
                raise KeyError(f"ChunkCritic: neither {latent_key!r} nor {self.history_key!r} in the tensordict")
            latent = history[:, -1]
        check_shape(f"ChunkCritic {latent_key!r}", latent, ("B", *self.latent_shape))
        batch = latent.shape[0]
        state = get_input(tensordict, state_key, (batch, self.state_dim))
        text = get_input(tensordict, text_key, (batch, *self.text_shape))
        return self.observe(latent, state, text)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.in_keys[3])
        tensordict.set(self.out_keys[0], self.value(self.read_observation(tensordict), chunk))
        return tensordict


class ObservationValue(nn.Module):
    """``V(o)``: the value of an observation, read as :class:`ChunkCritic` reads it (its :meth:`~ChunkCritic.observe`
    vector, ``[*B, D]``), one MLP of the critic's shape. IQL's value (Kostrikov et al. 2022): an expectile of the
    critic's values over the chunks the data took from ``o``, the bootstrap target of the critic.

    Examples:
        >>> import torch
        >>> ObservationValue(65, hidden=32)(torch.randn(2, 65)).shape
        torch.Size([2])
    """

    def __init__(self, observation_dim: int, *, hidden: int = 256) -> None:
        super().__init__()
        check_positive_int("ObservationValue", "hidden", hidden)
        self.mlp = _member(observation_dim, hidden)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.mlp(observation)[..., 0]
