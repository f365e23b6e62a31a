"""Video and action experts as a mixture of transformers (as in Fast-WAM).

Each layer: each expert computes its own Q/K/V (adaLN-modulated pre-norm,
per-head RMS QK-norm); ONE attention runs over the concatenated
``[video ; action]`` tokens under the group mask below; each expert then
applies its own output projection, text cross-attention and FFN, modulated
by its own flow time ``tau`` (adaLN shift/scale/gate as in Wan2.2). Positions
are learned absolute embeddings added by the caller, not RoPE.

Token groups and who may attend to whom (rows: queries, columns: keys)::

                 first  future  prefix  action
    first frame    x
    future video   x      x
    prefix         x              x
    action         x              x       x

Video never sees actions, and the first frame (the clean current
observation) sees only itself — so the first frame's and the prefix's keys
and values do not depend on the noisy actions and can be cached across the
Euler steps of inference (:class:`KVCache`).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from aed_rl.modules._init import modulation_table, redraw_
from aed_rl.modules._weight_cache import WeightCache
from aed_rl.modules.attention import Attention, FeedForward

__all__ = [
    "FIRST_FRAME",
    "FUTURE_VIDEO",
    "PREFIX",
    "ACTION",
    "VISIBILITY",
    "joint_mask",
    "Stream",
    "KVCache",
    "TimeEmbedding",
    "ExpertLayer",
    "JointLayer",
    "current_layer_name",
    "MixtureOfTransformers",
]

FIRST_FRAME, FUTURE_VIDEO, PREFIX, ACTION = 0, 1, 2, 3
#: ``VISIBILITY[query_group, key_group]``: may a query of that group attend to that key.
VISIBILITY = torch.tensor(
    [
        [1, 0, 0, 0],
        [1, 1, 0, 0],
        [1, 0, 1, 0],
        [1, 0, 1, 1],
    ],
    dtype=torch.bool,
)


def joint_mask(query_groups: torch.Tensor, key_groups: torch.Tensor) -> torch.Tensor:
    """``query_groups: long [T_q]``, ``key_groups: long [T_k]`` -> bool ``[T_q, T_k]`` (True = attend)."""
    table = VISIBILITY.to(query_groups.device)
    return table[query_groups[:, None], key_groups[None, :]]


@dataclass
class Stream:
    """One expert's tokens, as consecutive segments that share a group and a flow time.

    Attributes:
        x: tokens ``[B, T, d]``.
        segments: ``(group, length)`` per segment, in token order (lengths sum to ``T``).
        mods: per segment, the expert's time modulation ``[B, 6, d]`` for its ``tau``.
    """

    x: torch.Tensor
    segments: list[tuple[int, int]]
    mods: list[torch.Tensor]

    @property
    def lengths(self) -> list[int]:
        return [n for _, n in self.segments]

    def groups(self) -> torch.Tensor:
        return torch.cat([torch.full((n,), g, dtype=torch.long) for g, n in self.segments]).to(self.x.device)

    @staticmethod
    def join(*streams: "Stream | None") -> "Stream":
        """The given streams (``None``s skipped) one after the other: tokens, segments and mods concatenated."""
        given = [s for s in streams if s is not None]
        if len(given) == 1:
            return given[0]
        return Stream(torch.cat([s.x for s in given], 1), [g for s in given for g in s.segments],
                      [m for s in given for m in s.mods])


@dataclass
class KVCache:
    """Per-layer keys/values ``[B, heads, T_c, head_dim]`` of cached tokens and their groups ``long [T_c]``."""

    keys: list[torch.Tensor] = field(default_factory=list)
    values: list[torch.Tensor] = field(default_factory=list)
    groups: torch.Tensor | None = None
    #: the action expert's per-layer text/state cross-attention K/V (fixed for a chunk)
    action_context: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)

    def extended(self, later: "KVCache", tokens: int) -> "KVCache":
        """This cache followed by the first ``tokens`` tokens of ``later`` (a cache returned by a later call)."""
        return KVCache(
            keys=[torch.cat([old, new[:, :, :tokens]], 2) for old, new in zip(self.keys, later.keys)],
            values=[torch.cat([old, new[:, :, :tokens]], 2) for old, new in zip(self.values, later.values)],
            groups=torch.cat([self.groups, later.groups[:tokens]]),
            action_context=self.action_context,
        )


class TimeEmbedding(nn.Module):
    """Sinusoidal ``tau`` embedding -> MLP -> (``t_emb [B, d]``, adaLN modulation ``[B, 6, d]``).

    Shared by all layers of one expert; each layer adds its own learned offset (Wan2.2).
    """

    def __init__(self, dim: int, frequencies: int = 256) -> None:
        super().__init__()
        self.frequencies = frequencies
        self.mlp = nn.Sequential(nn.Linear(frequencies, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.to_mod = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        self._clean = WeightCache()

    def clean(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` at ``tau = 0`` for ``batch`` samples (clean tokens: the first frame, the prefix):
        ``([B, d], [B, 6, d])``; under inference mode computed once per weights, then expanded."""
        device = self.mlp[0].weight.device
        if not torch.is_inference_mode_enabled():
            return self(torch.zeros(batch, device=device))
        emb, mod = self._clean.get(self.parameters(), lambda: self(torch.zeros(1, device=device)))
        return emb.expand(batch, -1), mod.expand(batch, -1, -1)

    def forward(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``tau: [B]`` in ``[0, 1]`` -> ``([B, d], [B, 6, d])`` of the parameters' dtype.

        The sinusoids are computed in float32 (in float64 for a float64 model): the arguments reach
        ``1000 tau``, where a 16-bit float has a resolution of several radians.
        """
        dtype = self.mlp[0].weight.dtype
        precision = torch.promote_types(dtype, torch.float32)
        half = self.frequencies // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=tau.device, dtype=precision) / half)
        args = 1000.0 * tau.to(precision)[:, None] * freqs[None]
        emb = self.mlp(torch.cat([args.cos(), args.sin()], dim=-1).to(dtype))
        return emb, self.to_mod(emb).unflatten(-1, (6, -1))


class ExpertLayer(nn.Module):
    """One expert's half of a mixture-of-transformers layer (its own parameters only).

    Args:
        dim: expert width (``d_v`` or ``d_a``).
        heads, head_dim: joint-attention heads (shared by both experts).
        context_dim: width of the conditioning tokens its cross-attention reads.

    Keyword Args:
        mlp_ratio: FFN expansion.
        injection_dim: if set, a residual cross-attention to injected tokens of
            this width (the cross-attention ablation of App. H.5).
    """

    def __init__(self, dim: int, heads: int, head_dim: int, context_dim: int, *, mlp_ratio: float = 4.0, injection_dim: int | None = None) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        inner = heads * head_dim
        # rows: shift, scale, gate (attention), shift, scale, gate (FFN); scales act as
        # ``x * scale`` (not ``1 + scale``), so they start near 1
        self.modulation = nn.Parameter(modulation_table(6, dim, scale_rows=(1, 4)))
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * inner)
        self.q_norm = nn.RMSNorm(head_dim, eps=1e-6)  # per-head QK-norm
        self.k_norm = nn.RMSNorm(head_dim, eps=1e-6)
        self.out = nn.Linear(inner, dim)
        self.context_norm = nn.LayerNorm(dim, eps=1e-6)
        self.context_attn = Attention(dim, heads, kv_dim=context_dim, head_dim=head_dim)
        if injection_dim is not None:
            self.injection_norm = nn.LayerNorm(dim, eps=1e-6)
            self.injection_attn = Attention(dim, heads, kv_dim=injection_dim, head_dim=head_dim)
        else:
            self.injection_attn = None
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ffn = FeedForward(dim, mlp_ratio)

    def reset_parameters(self) -> None:
        """Re-draw the modulation (the layers reset themselves)."""
        redraw_(self.modulation, modulation_table(6, self.modulation.shape[-1], scale_rows=(1, 4)))

    @staticmethod
    def _modulate(x: torch.Tensor, mods: list[tuple[torch.Tensor, ...]], lengths: Sequence[int], shift: int,
                  scale: int) -> torch.Tensor:
        if len(mods) == 1:
            return torch.addcmul(mods[0][shift], x, mods[0][scale])
        return torch.cat([torch.addcmul(m[shift], p, m[scale]) for p, m in zip(x.split(lengths, dim=1), mods)], dim=1)

    @staticmethod
    def _gated(x: torch.Tensor, y: torch.Tensor, mods: list[tuple[torch.Tensor, ...]], lengths: Sequence[int],
               gate: int) -> torch.Tensor:
        if len(mods) == 1:
            return torch.addcmul(x, y, mods[0][gate])
        return x + torch.cat([p * m[gate] for p, m in zip(y.split(lengths, dim=1), mods)], dim=1)

    def layer_mods(self, stream: Stream) -> list[tuple[torch.Tensor, ...]]:
        """Per segment, ``(shift, scale, gate)`` of attention then FFN, each ``[B, 1, d]``:
        the stream's time modulation plus this layer's learned offset."""
        return [(mod + self.modulation).unsqueeze(2).unbind(1) for mod in stream.mods]

    # The layers run as functional calls on the modules' own parameters: the same ops as their forward,
    # minus the module dispatch, which dominates an Euler step at batch 1 on a CPU.
    def project(self, x: torch.Tensor, mods: list[tuple[torch.Tensor, ...]],
                lengths: Sequence[int] = ()) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Q, K, V ``[B, heads, T, head_dim]`` of ``x [B, T, d]``.

        ``mods``: per segment the six modulations of :meth:`layer_mods` (broadcastable to the segment);
        ``lengths``: the segments' token counts (unused for one segment).
        """
        h = self._modulate(F.layer_norm(x, x.shape[-1:], eps=self.norm1.eps), mods, lengths, 0, 1)
        qkv = F.linear(h, self.qkv.weight, self.qkv.bias)
        q, k, v = qkv.unflatten(-1, (3, self.heads, self.head_dim)).permute(2, 0, 3, 1, 4).unbind(0)
        q = F.rms_norm(q, (self.head_dim,), self.q_norm.weight, self.q_norm.eps)
        k = F.rms_norm(k, (self.head_dim,), self.k_norm.weight, self.k_norm.eps)
        return q, k, v

    def finish(self, x: torch.Tensor, mods: list[tuple[torch.Tensor, ...]], attn: torch.Tensor,
               context_kv: tuple[torch.Tensor, torch.Tensor], injected: torch.Tensor | None,
               lengths: Sequence[int] = ()) -> torch.Tensor:
        """Residual update of ``x [B, T, d]`` from its joint attention output ``attn [B, heads, T, head_dim]``:
        output projection, [injection cross-attention], conditioning cross-attention (K/V ``context_kv``), FFN."""
        x = self._gated(x, F.linear(attn.transpose(1, 2).flatten(2), self.out.weight, self.out.bias), mods, lengths, 2)
        if self.injection_attn is not None:
            x = x + self.injection_attn(self.injection_norm(x), injected)
        ca, cn = self.context_attn, self.context_norm
        q = ca.split_heads(F.linear(F.layer_norm(x, x.shape[-1:], cn.weight, cn.bias, cn.eps), ca.to_q.weight, ca.to_q.bias))
        out = F.scaled_dot_product_attention(q, *context_kv)
        x = x + F.linear(out.transpose(1, 2).flatten(2), ca.to_out.weight, ca.to_out.bias)
        h = self._modulate(F.layer_norm(x, x.shape[-1:], eps=self.norm2.eps), mods, lengths, 3, 4)
        up, act, down = self.ffn
        return self._gated(x, F.linear(act(F.linear(h, up.weight, up.bias)), down.weight, down.bias), mods, lengths, 5)

    def cached_step(self, x: torch.Tensor, mods: tuple[torch.Tensor, ...], past_k: torch.Tensor, past_v: torch.Tensor,
                    context_kv: tuple[torch.Tensor, torch.Tensor], injected: torch.Tensor | None, *,
                    mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Inference: :meth:`project`, the joint attention and :meth:`finish` of ``x [B, T, d]`` against cached keys.

        ``x`` attends to the cached ``past_k``/``past_v`` ``[B, heads, T_c, head_dim]`` and to itself, under
        ``mask`` (additive float or bool, ``[T, T_c + T]``; ``None``: every key visible). ``mods``: the six
        ``(shift, scale, gate) x 2`` modulations, each broadcastable to ``x`` (``[B, T, d]`` per token when
        ``x`` holds segments at different taus). Returns the new ``x`` and this layer's K, V of ``x``.
        """
        q, k, v = self.project(x, [mods])
        attn = F.scaled_dot_product_attention(q, torch.cat([past_k, k], 2), torch.cat([past_v, v], 2), attn_mask=mask)
        return self.finish(x, [mods], attn, context_kv, injected), k, v


class JointLayer(nn.Module):
    """One depth of :class:`MixtureOfTransformers`: the video and the action expert's layers around their one
    joint attention.

    Everything a depth computes from its weights happens inside :meth:`forward`, so a depth can be one unit of a
    sharding engine (FSDP2's ``fully_shard`` gathers a unit's weights in its forward hooks) or of activation
    checkpointing.
    """

    def __init__(self, video: ExpertLayer, action: ExpertLayer) -> None:
        super().__init__()
        self.video, self.action = video, action

    def forward(self, xs: Sequence[torch.Tensor], streams: Sequence[tuple[str, Stream]], mask: torch.Tensor,
                contexts: dict[str, torch.Tensor | tuple[torch.Tensor, torch.Tensor]], *,
                injected: torch.Tensor | None = None,
                past: tuple[torch.Tensor, torch.Tensor] | None = None,
                ) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
        """The streams' tokens through this depth.

        Args:
            xs: per stream its tokens ``[B, T_s, d_s]`` (the streams' own ``x`` is not read).
            streams: ``("video" | "action", stream)`` in token order, for their segments and modulations.
            mask: bool ``[T_q, T_p + T_q]`` over ``past`` and the streams' tokens (:func:`joint_mask`).
            contexts: per expert in ``streams``, its embedded conditioning tokens ``[B, T_c, d_s]`` or their
                K/V ``[B, heads, T_c, head_dim]`` already computed (an inference cache's).
            injected: ``[B, V, d_a]`` for the action expert's injection cross-attention.
            past: cached K/V ``[B, heads, T_p, head_dim]`` the streams' queries also attend to.

        Returns:
            the updated tokens per stream, and this depth's K, V of the streams' tokens
            ``[B, heads, sum T_s, head_dim]``.
        """
        layers = [getattr(self, name) for name, _ in streams]
        mods = [layer.layer_mods(s) for layer, (_, s) in zip(layers, streams)]
        qkv = [layer.project(x, m, s.lengths) for layer, x, m, (_, s) in zip(layers, xs, mods, streams)]
        q, k, v = (t[0] if len(qkv) == 1 else torch.cat(t, dim=2) for t in zip(*qkv))
        keys, values = (k, v) if past is None else (torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2))
        out = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask).split([x.shape[1] for x in xs], dim=2)
        xs = tuple(layer.finish(x, m, o, self._context_kv(layer, contexts[name]),
                                injected if name == "action" else None, s.lengths)
                   for layer, x, m, o, (name, s) in zip(layers, xs, mods, out, streams))
        return xs, k, v

    @staticmethod
    def _context_kv(layer: ExpertLayer, context: torch.Tensor | tuple[torch.Tensor, torch.Tensor]):
        return context if isinstance(context, tuple) else layer.context_attn.keys_values(context)


#: A depth's parameter names before each depth became one :class:`JointLayer` module.
_FORMER_LAYER_NAME = re.compile(r"(^|\.)(video|action)_layers\.(\d+)\.")


def current_layer_name(name: str) -> str:
    """A parameter name from before each depth was one :class:`JointLayer`, as it is now
    (``mot.video_layers.1.qkv.weight`` -> ``mot.layers.1.video.qkv.weight``); other names as they are.

    Examples:
        >>> current_layer_name("mot.action_layers.0.out.bias"), current_layer_name("mot.video_time.mlp.0.bias")
        ('mot.layers.0.action.out.bias', 'mot.video_time.mlp.0.bias')
    """
    return _FORMER_LAYER_NAME.sub(r"\1layers.\3.\2.", name)


def _rename_former_layer_keys(module: nn.Module, state_dict: dict, prefix: str, *args) -> None:
    """``load_state_dict`` pre-hook: a state_dict from before the :class:`JointLayer` modules loads."""
    for key in [key for key in state_dict if key.startswith(prefix)]:
        if (now := prefix + current_layer_name(key[len(prefix):])) != key:
            state_dict[now] = state_dict.pop(key)


def _context_embedding(context_dim: int, dim: int) -> nn.Module:
    return nn.Sequential(nn.Linear(context_dim, dim), nn.GELU(), nn.Linear(dim, dim))


class MixtureOfTransformers(nn.Module):
    """``layers`` joint layers of a video expert and an action expert.

    Args:
        video_dim: ``d_v``.
        model_dim: ``d_a``, the action expert's width.
        layers: depth of both experts.
        heads, head_dim: joint attention (each expert projects to ``heads * head_dim``).
        context_dim: text/state conditioning width ``d_c``.

    Keyword Args:
        mlp_ratio: FFN expansion.
        injection_dim: width of tokens injected into the action expert by
            residual cross-attention (``None``: no such modules).

    Attributes:
        activation_checkpointing: when set (``TrainConfig.activation_checkpointing``), a forward that records
            gradients keeps only each joint layer's input tokens and recomputes the layer in backward
            (``torch.utils.checkpoint``, non-reentrant): activation memory of one layer instead of all, for
            about one more forward of compute; the same gradients.

    Examples:
        >>> import torch
        >>> mot = MixtureOfTransformers(32, 16, layers=2, heads=2, head_dim=8, context_dim=12)
        >>> tv, ta = mot.video_time(torch.zeros(2))[1], mot.action_time(torch.rand(2))[1]
        >>> video = Stream(torch.randn(2, 6, 32), [(FIRST_FRAME, 6)], [tv])
        >>> action = Stream(torch.randn(2, 4, 16), [(ACTION, 4)], [ta])
        >>> xv, xa, _ = mot(video, action, torch.randn(2, 3, 12))
        >>> xv.shape, xa.shape
        (torch.Size([2, 6, 32]), torch.Size([2, 4, 16]))
    """

    def __init__(
        self,
        video_dim: int,
        model_dim: int,
        *,
        layers: int,
        heads: int,
        head_dim: int,
        context_dim: int,
        mlp_ratio: float = 4.0,
        injection_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.video_time = TimeEmbedding(video_dim)
        self.action_time = TimeEmbedding(model_dim)
        # Each expert embeds the conditioning once (Wan2.2's text embedding), so its
        # layers' cross-attention reads expert-width tokens, not d_c-wide ones.
        self.video_context = _context_embedding(context_dim, video_dim)
        self.action_context = _context_embedding(context_dim, model_dim)
        # drawn in this order (every video layer, then every action layer), as before the depths were modules
        video_layers = [ExpertLayer(video_dim, heads, head_dim, video_dim, mlp_ratio=mlp_ratio) for _ in range(layers)]
        action_layers = [ExpertLayer(model_dim, heads, head_dim, model_dim, mlp_ratio=mlp_ratio,
                                     injection_dim=injection_dim) for _ in range(layers)]
        self.layers = nn.ModuleList(JointLayer(v, a) for v, a in zip(video_layers, action_layers))
        self.activation_checkpointing = False
        self.register_load_state_dict_pre_hook(_rename_former_layer_keys)

    @property
    def video_layers(self) -> tuple[ExpertLayer, ...]:
        """The video expert's layer of each depth."""
        return tuple(depth.video for depth in self.layers)

    @property
    def action_layers(self) -> tuple[ExpertLayer, ...]:
        """The action expert's layer of each depth."""
        return tuple(depth.action for depth in self.layers)

    def context_keys_values(self, context: torch.Tensor, expert: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-layer text/state cross-attention K/V of ``expert`` (``"video"`` or ``"action"``)."""
        embed, layers = (
            (self.video_context, self.video_layers) if expert == "video" else (self.action_context, self.action_layers)
        )
        tokens = embed(context)
        return [layer.context_attn.keys_values(tokens) for layer in layers]

    def step_modulations(self, mod: torch.Tensor) -> list[torch.Tensor]:
        """``mod [..., 6, d]`` (:attr:`action_time` of some taus) -> per action layer ``[..., 6, d]`` with the
        layer's offset added: what :meth:`cached_action_step` reads (computed once per chunk for the tau grid)."""
        return [mod + layer.modulation for layer in self.action_layers]

    def cached_action_step(self, x: torch.Tensor, layer_mods: list[torch.Tensor], past: KVCache, *,
                           injected: torch.Tensor | None = None,
                           mask: torch.Tensor | None = None) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """Inference: the action expert alone on ``x [B, T, d_a]`` against the cached keys/values ``past``.

        ``layer_mods``: per action layer ``[..., 6, d_a]`` (:meth:`step_modulations`; ``[B, 6, T, d_a]``
        for per-token modulations). ``mask``: ``[T, T_c + T]`` (see :meth:`ExpertLayer.cached_step`);
        ``None`` when every key is visible — the noisy actions see the first frame, the prefix and each
        other. Same result as :meth:`forward` with ``video=None`` to float tolerance, without its per-call
        group bookkeeping: at batch 1 on a CPU an Euler step is dominated by per-op overhead.

        Returns the final tokens and each layer's K, V of ``x``.
        """
        kv = []
        for i, (layer, mod) in enumerate(zip(self.action_layers, layer_mods)):
            mods = mod.unbind(-3) if mod.dim() == 4 else mod.unsqueeze(-2).unbind(-3)
            x, k, v = layer.cached_step(x, mods, past.keys[i], past.values[i], past.action_context[i], injected,
                                        mask=mask)
            kv.append((k, v))
        return x, kv

    def forward(
        self,
        video: Stream | None,
        action: Stream | None,
        context: torch.Tensor,
        *,
        injected: torch.Tensor | None = None,
        past: KVCache | None = None,
        return_cache: bool = False,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, KVCache | None]:
        """Run all layers.

        Args:
            video, action: the streams (either may be ``None``).
            context: ``[B, T_c, d_c]`` text + state tokens, seen by both experts.
            injected: ``[B, V, d_a]`` for the cross-attention injection ablation.
            past: cached keys/values prepended to every layer's keys (queries
                come only from the given streams).
            return_cache: also return this call's keys/values per layer.

        Returns:
            final video tokens, final action tokens, the cache (or ``None``).
        """
        streams = [(name, s) for name, s in (("video", video), ("action", action)) if s is not None]
        q_groups = torch.cat([s.groups() for _, s in streams])
        k_groups = q_groups if past is None else torch.cat([past.groups, q_groups])
        mask = joint_mask(q_groups, k_groups)  # no empty rows: every group sees itself
        # each depth computes its layers' conditioning K/V from the embedded tokens, unless a cache holds them
        cached = past.action_context if past is not None and past.action_context else None
        cache = None
        if return_cache:
            cached = cached or self.context_keys_values(context, "action")
            cache = KVCache(groups=q_groups, action_context=cached)
        tokens = {name: (self.video_context if name == "video" else self.action_context)(context)
                  for name, _ in streams if not (name == "action" and cached)}
        xs = tuple(s.x for _, s in streams)
        for i, depth in enumerate(self.layers):
            contexts = {name: cached[i] if name == "action" and cached else tokens[name] for name, _ in streams}
            kv = None if past is None else (past.keys[i], past.values[i])
            if self.activation_checkpointing and torch.is_grad_enabled() and cache is None:
                # its activations recomputed in backward
                xs, k, v = checkpoint(depth, xs, streams, mask, contexts, injected=injected, past=kv,
                                      use_reentrant=False)
            else:
                xs, k, v = depth(xs, streams, mask, contexts, injected=injected, past=kv)
            if cache is not None:
                cache.keys.append(k)
                cache.values.append(v)
        final = dict(zip((name for name, _ in streams), xs))
        return final.get("video"), final.get("action"), cache
