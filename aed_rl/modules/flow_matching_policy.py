"""The plain flow-matching baseline: AED's action expert without the video expert and without the AED prefix.

:class:`ActionTransformer` is a stack of the action expert's layers
(:class:`~aed_rl.modules.experts.ExpertLayer`: adaLN time modulation,
self-attention over the ``H`` action tokens, cross-attention to the
conditioning, FFN) whose conditioning tokens are the instruction embedding,
the state and the current frame's frozen VAE latents — the same inputs the
AED world model sees of the present, minus its history. The video expert is
gone, so the latents enter by cross-attention in every layer instead of by
joint attention with video tokens.

:class:`FlowMatchingActionModel` is its TensorDict face for
:class:`~aed_rl.objectives.FlowMatchingLoss` (``video=False``: the same action
loss as AED) and for :class:`~aed_rl.modules.FlowMatchingSampler`
(``cached=False``: the same Euler steps). The diffusion baseline reuses the
same network as its noise predictor (:mod:`aed_rl.modules.diffusion_policy`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from aed_rl import keys as K
from aed_rl.modules._checks import check_switch, get_input
from aed_rl.modules._init import position_table, redraw_
from aed_rl.modules.experts import ACTION, ExpertLayer, Stream, TimeEmbedding, _context_embedding
from aed_rl.modules.state_conditioning import STATE_CONDITIONINGS
from aed_rl.modules.world_action_model import OutputHead

__all__ = ["ActionTransformer", "FlowMatchingActionModel"]


class ActionTransformer(nn.Module):
    """``(x [B, H, d_f], tau [B], latents [B, R, c_z], state [B, d_s], text [B, T_c, d_c]) -> [B, H, d_f]``.

    Action tokens ``x W + p`` (learned positions) pass ``layers`` action-expert
    layers modulated by ``tau`` (``[0, 1]``); each layer cross-attends to
    ``[MLP(text ; W_s state) ; W_z latents + p_z]`` (``T_c + 1 + R`` tokens of
    width ``d_a``); an adaLN head reads out ``d_f`` per step. With
    ``state_conditioning="token+actions"`` every action token also gets
    ``W_a state``, as in :class:`~aed_rl.modules.AEDWorldActionModel`.

    Keyword Args:
        action_dim: ``d_f``. state_dim: ``d_s``. latent_channels: ``c_z``. latent_tokens: ``R``.
        text_dim: ``d_c``. model_dim: ``d_a``. layers, heads, head_dim: the layers' sizes.
        horizon: ``H``. mlp_ratio: FFN expansion.
        state_conditioning: one of :data:`~aed_rl.modules.state_conditioning.STATE_CONDITIONINGS`.

    Examples:
        >>> import torch
        >>> net = ActionTransformer(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6, text_dim=12,
        ...     model_dim=32, layers=2, heads=2, head_dim=16, horizon=8)
        >>> net(torch.randn(2, 8, 4), torch.rand(2), torch.randn(2, 6, 8), torch.randn(2, 5), torch.randn(2, 3, 12)).shape
        torch.Size([2, 8, 4])
    """

    #: The architecture switches it shares with :class:`~aed_rl.modules.AEDWorldActionModel` (keyword -> values).
    SWITCHES: dict[str, tuple[str, ...]] = {"state_conditioning": tuple(STATE_CONDITIONINGS)}

    def __init__(self, *, action_dim: int, state_dim: int, latent_channels: int, latent_tokens: int, text_dim: int,
                 model_dim: int, layers: int, heads: int, head_dim: int, horizon: int, mlp_ratio: float = 4.0,
                 state_conditioning: str = "token") -> None:
        super().__init__()
        state_to_actions = check_switch("ActionTransformer", "state_conditioning", state_conditioning,
                                        STATE_CONDITIONINGS)
        self.action_dim, self.state_dim, self.text_dim = action_dim, state_dim, text_dim
        self.latent_channels, self.latent_tokens, self.horizon = latent_channels, latent_tokens, horizon
        self.time = TimeEmbedding(model_dim)
        self.action_embed = nn.Linear(action_dim, model_dim)
        self.action_pos = nn.Parameter(position_table(horizon, model_dim))
        self.state_embed = nn.Linear(state_dim, text_dim)  # proprio: one extra text-width token, as in AED
        self.state_to_actions = state_to_actions(state_dim, model_dim)
        self.text_context = _context_embedding(text_dim, model_dim)
        self.latent_embed = nn.Linear(latent_channels, model_dim)
        self.latent_pos = nn.Parameter(position_table(latent_tokens, model_dim))
        self.layers = nn.ModuleList(
            ExpertLayer(model_dim, heads, head_dim, model_dim, mlp_ratio=mlp_ratio) for _ in range(layers)
        )
        self.head = OutputHead(model_dim, action_dim)

    def reset_parameters(self) -> None:
        """Re-draw the positional tables (the layers reset themselves)."""
        for table in (self.action_pos, self.latent_pos):
            redraw_(table, position_table(*table.shape))

    def context(self, latents: torch.Tensor, state: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """The conditioning tokens ``[B, T_c + 1 + R, d_a]``."""
        words = self.text_context(torch.cat([text, self.state_embed(state)[:, None]], dim=1))
        return torch.cat([words, self.latent_embed(latents) + self.latent_pos], dim=1)

    def forward(self, x: torch.Tensor, tau: torch.Tensor, latents: torch.Tensor, state: torch.Tensor,
                text: torch.Tensor) -> torch.Tensor:
        context = self.context(latents, state, text)
        emb, mod = self.time(tau)
        tokens = self.action_embed(x) + self.action_pos
        if self.state_to_actions is not None:
            tokens = tokens + self.state_to_actions(state)[:, None]
        stream = Stream(tokens, [(ACTION, self.horizon)], [mod])
        for layer in self.layers:
            mods = layer.layer_mods(stream)
            q, k, v = layer.project(stream.x, mods)
            attn = F.scaled_dot_product_attention(q, k, v)  # the action tokens see each other
            stream.x = layer.finish(stream.x, mods, attn, layer.context_attn.keys_values(context), None)
        return self.head(stream.x, emb)


class FlowMatchingActionModel(TensorDictModuleBase):
    """The flow-matching baseline: an :class:`ActionTransformer` predicting the velocity ``eps - x`` (paper Eq. 1).

    Reads ``latent_key`` ``[B, R, c_z]`` (the current frame), ``state_key``
    ``[B, d_s]``, ``instruction_key`` ``[B, T_c, d_c]``, ``noisy_action_key``
    ``[B, H, d_f]`` and ``tau_key`` ``[B]``; writes ``velocity_key`` ``[B, H, d_f]``.
    :meth:`action_velocity` is the same prediction for
    :class:`~aed_rl.modules.FlowMatchingSampler` (``cached=False``).

    Keyword Args:
        **sizes: :class:`ActionTransformer`'s.
        latent_key, state_key, instruction_key, noisy_action_key, tau_key, velocity_key: TensorDict keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys as K
        >>> from aed_rl.modules import FlowMatchingSampler
        >>> model = FlowMatchingActionModel(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6,
        ...     text_dim=12, model_dim=32, layers=1, heads=2, head_dim=16, horizon=8)
        >>> td = TensorDict({K.CURRENT_LATENT_KEY: torch.randn(2, 6, 8), K.STATE_KEY: torch.randn(2, 5),
        ...     K.INSTRUCTION_EMBEDDING_KEY: torch.randn(2, 3, 12)}, batch_size=[2])
        >>> FlowMatchingSampler(model, steps=4, cached=False).sample(td).shape
        torch.Size([2, 8, 4])
    """

    def __init__(self, *, latent_key: NestedKey = K.CURRENT_LATENT_KEY, state_key: NestedKey = K.STATE_KEY,
                 instruction_key: NestedKey = K.INSTRUCTION_EMBEDDING_KEY,
                 noisy_action_key: NestedKey = K.NOISY_ACTION_KEY, tau_key: NestedKey = K.ACTION_TAU_KEY,
                 velocity_key: NestedKey = K.ACTION_VELOCITY_KEY, **sizes) -> None:
        super().__init__()
        self.transformer = ActionTransformer(**sizes)
        self.condition_keys = [latent_key, state_key, instruction_key]
        self.in_keys = [*self.condition_keys, noisy_action_key, tau_key]
        self.out_keys = [velocity_key]

    @property
    def horizon(self) -> int:
        return self.transformer.horizon

    @property
    def action_dim(self) -> int:
        return self.transformer.action_dim

    @property
    def param_dtype(self) -> torch.dtype:
        """The parameters' dtype: every float input must have it (else a ``ValueError`` naming the key)."""
        return self.transformer.action_embed.weight.dtype

    def _conditioning(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        net, dtype = self.transformer, self.param_dtype
        latent_key, state_key, text_key = self.condition_keys
        latents = get_input(td, latent_key, ("B", net.latent_tokens, net.latent_channels), dtype)
        batch = latents.shape[0]
        return (latents, get_input(td, state_key, (batch, net.state_dim), dtype),
                get_input(td, text_key, (batch, "T_c", net.text_dim), dtype))

    def action_velocity(self, tensordict: TensorDictBase, noisy_action: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """The velocity ``[B, H, d_f]`` of ``noisy_action [B, H, d_f]`` at ``tau [B]``."""
        return self.transformer(noisy_action, tau, *self._conditioning(tensordict))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        conditioning = self._conditioning(tensordict)
        batch = conditioning[0].shape[0]
        noisy = get_input(tensordict, self.in_keys[3], (batch, self.horizon, self.action_dim), self.param_dtype)
        tau = get_input(tensordict, self.in_keys[4], (batch,), self.param_dtype)
        tensordict.set(self.out_keys[0], self.transformer(noisy, tau, *conditioning))
        return tensordict
