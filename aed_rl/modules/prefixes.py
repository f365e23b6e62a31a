"""The AED prefix as pluggable strategies: the history -> the ``V`` tokens the action expert is conditioned on.

Three registries, one per switch of :class:`~aed_rl.modules.AEDWorldActionModel` (how the tokens then enter
the action expert is :mod:`aed_rl.modules.injections`):

- :data:`PREFIXES` (``prefix``, App. H.5 "prefix content"): ``aed``, the paper's
  ``e_v = E(f*, z_hat_v^h)`` (Eq. 6); ``action_only``, ``f*`` itself, no visual conditioning (-VC);
  ``vision_only``, learned queries in place of ``f*``, visually conditioned; ``none``, no prefix (-AED).
- :data:`ACTION_ENCODINGS` (``action_encoding``, App. H.2): how the past actions become ``f* [B, V, d_a]``:
  ``tokens``, the FAST ids through the dictionary (Eqs. 3-4, Agg->Tok or Tok->Agg); ``mlp``, the
  aggregated endpoints ``a_hat^h`` (Eq. 2) through an MLP.
- :data:`MEMORY_SOURCES` (``memory_source``): what the visual memory ``z_hat_v^h`` (Eq. 5) compresses:
  ``latent``, the VAE latents plus learned frame/patch positions (App. C.1: "historical visual features are
  extracted by the VAE"); ``video_tokens``, the video expert's embedded ``d_v`` tokens (Eq. 5's
  ``z_v^h in R^{R x d_v}``), ~``d_v / c_z`` times costlier.

Every prefix is called as ``prefix(tensordict, history_keys, history, embed_video)`` and returns its stages
by name (``"f_star"``, ``"e_v"``); :attr:`Prefix.output` names the stage that is the prefix.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from aed_rl.modules._checks import get_input
from aed_rl.modules._init import position_table, redraw_
from aed_rl.modules.dictionary import ActionExperienceDictionary
from aed_rl.modules.dictionary_encoder import DictionaryEncoder
from aed_rl.modules.mlp_action_encoder import MLPActionEncoder
from aed_rl.modules.visual_memory import VisualMemoryCompressor

__all__ = [
    "ACTION_ENCODINGS",
    "MEMORY_SOURCES",
    "PREFIXES",
    "AEDPrefix",
    "ActionEncoding",
    "ActionOnlyPrefix",
    "LatentMemory",
    "NoPrefix",
    "Prefix",
    "PrefixSizes",
    "VideoTokenMemory",
    "VisionOnlyPrefix",
]

#: ``latents [B, F, R, c_z]`` -> the video expert's tokens ``[B, F, R, d_v]`` (frame positions from 0).
EmbedVideo = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class PrefixSizes:
    """The sizes a prefix is built from (the model's; symbols as in :class:`~aed_rl.modules.AEDWorldActionModel`)."""

    action_dim: int  #: ``d_f``
    latent_channels: int  #: ``c_z``
    latent_tokens: int  #: ``R``
    video_dim: int  #: ``d_v``
    vocab_size: int  #: dictionary entries ``N``
    model_dim: int  #: ``d_a``
    aed_heads: int  #: ``psi``
    memory_queries: int  #: ``L``
    memory_blocks: int
    encoder_blocks: int
    intervals: int  #: ``V``
    mlp_ratio: float


# -- action encodings: the past actions -> f* [B, V, d_a] ------------------------------------------------------
@dataclass(frozen=True)
class ActionEncoding:
    """How the past actions become ``f* [B, V, d_a]`` (one ``action_encoding`` value).

    Attributes:
        fields: the :class:`~aed_rl.modules.ModelKeys` fields it reads, in :attr:`read`'s order.
        build: ``sizes -> encoder``, whose forward maps :attr:`read`'s tensors to ``f*``.
        read: ``(tensordict, keys of fields, B, sizes, float dtype) -> the encoder's inputs``, checked
            (a ``ValueError`` naming the key for a missing input, a wrong shape or dtype).
    """

    fields: tuple[str, ...]
    build: Callable[[PrefixSizes], nn.Module]
    read: Callable[[TensorDictBase, list[NestedKey], int, PrefixSizes, torch.dtype], tuple[torch.Tensor, ...]]


def _read_token_ids(td: TensorDictBase, keys: list[NestedKey], batch: int, sizes: PrefixSizes,
                    dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """``token_ids`` int64/int32 ``[B, V, M]`` and ``token_mask`` of their shape."""
    ids = get_input(td, keys[0], (batch, sizes.intervals, "M"), (torch.int64, torch.int32))
    return ids, get_input(td, keys[1], tuple(ids.shape))


def _read_aggregated(td: TensorDictBase, keys: list[NestedKey], batch: int, sizes: PrefixSizes,
                     dtype: torch.dtype) -> tuple[torch.Tensor]:
    """``aggregated_action [B, V, d_f]`` of the parameters' dtype."""
    return (get_input(td, keys[0], (batch, sizes.intervals, sizes.action_dim), dtype),)


def _dictionary(sizes: PrefixSizes) -> ActionExperienceDictionary:
    return ActionExperienceDictionary(sizes.vocab_size, sizes.model_dim, sizes.intervals)


def _dictionary_per_token(sizes: PrefixSizes) -> ActionExperienceDictionary:
    return ActionExperienceDictionary(sizes.vocab_size, sizes.model_dim, sizes.intervals, projection="per_token")


def _mlp(sizes: PrefixSizes) -> MLPActionEncoder:
    return MLPActionEncoder(sizes.action_dim, sizes.model_dim, sizes.intervals)


#: ``tokens``: FAST ids -> dictionary (Eqs. 3-4); ``tokens_projected``: the same with every retrieved row
#: projected before the pooling (the reference code's); ``mlp``: aggregated endpoints -> MLP (App. H.2).
ACTION_ENCODINGS: dict[str, ActionEncoding] = {
    "tokens": ActionEncoding(("token_ids", "token_mask"), _dictionary, _read_token_ids),
    "tokens_projected": ActionEncoding(("token_ids", "token_mask"), _dictionary_per_token, _read_token_ids),
    "mlp": ActionEncoding(("aggregated_action",), _mlp, _read_aggregated),
}


# -- memory sources: the history frames -> z_hat_v^h [B, L, d_a] (Eq. 5) ---------------------------------------
class LatentMemory(nn.Module):
    """``memory_source="latent"``: ``z_hat_v^h`` of the VAE latents plus learned frame and patch positions.

    ``history [B, V+1, R, c_z]`` (+ ``positions [V+1, R, c_z]``) -> ``[B, L, d_a]`` (Eq. 5).
    """

    #: the history frames are not video-expert tokens: the current frame takes frame position 0
    video_embedded = False

    def __init__(self, sizes: PrefixSizes) -> None:
        super().__init__()
        self.compressor = VisualMemoryCompressor(sizes.model_dim, sizes.latent_channels, sizes.memory_queries,
                                                 sizes.aed_heads, sizes.memory_blocks, mlp_ratio=sizes.mlp_ratio)
        self.positions = nn.Parameter(position_table(sizes.intervals + 1, sizes.latent_tokens, sizes.latent_channels))

    def reset_parameters(self) -> None:
        """Re-draw the positions (the compressor resets itself)."""
        redraw_(self.positions, position_table(*self.positions.shape))

    def forward(self, history: torch.Tensor, embed_video: EmbedVideo) -> torch.Tensor:
        return self.compressor((history + self.positions).flatten(1, 2))


class VideoTokenMemory(nn.Module):
    """``memory_source="video_tokens"``: ``z_hat_v^h`` of the video expert's embedded history tokens.

    ``history [B, V+1, R, c_z]`` -> ``embed_video`` -> ``[B, V+1, R, d_v]`` -> ``[B, L, d_a]`` (Eq. 5).
    """

    #: the history frames are video-expert tokens at frame positions ``0..V``: the current frame's and the
    #: future frames' positions come after the ``V`` past ones
    video_embedded = True

    def __init__(self, sizes: PrefixSizes) -> None:
        super().__init__()
        self.compressor = VisualMemoryCompressor(sizes.model_dim, sizes.video_dim, sizes.memory_queries,
                                                 sizes.aed_heads, sizes.memory_blocks, mlp_ratio=sizes.mlp_ratio)

    def forward(self, history: torch.Tensor, embed_video: EmbedVideo) -> torch.Tensor:
        return self.compressor(embed_video(history).flatten(1, 2))


#: What the visual memory compresses (Eq. 5's ``z_v^h``).
MEMORY_SOURCES: dict[str, type[LatentMemory | VideoTokenMemory]] = {
    "latent": LatentMemory,
    "video_tokens": VideoTokenMemory,
}


# -- prefixes ---------------------------------------------------------------------------------------------------
class Prefix(nn.Module):
    """A prefix strategy: ``(tensordict, history_keys, history [B, V+1, R, c_z], embed_video)`` -> its stages.

    Built as ``cls(sizes, action_encoding, memory_source)`` (each takes the parts it uses); the stages are
    ``"f_star"``/``"e_v"`` ``[B, V, d_a]``, and :attr:`output` names the one that is the prefix.
    """

    #: the stage that is the prefix (``None``: no prefix)
    output: str | None = None
    #: the :class:`~aed_rl.modules.ModelKeys` fields of the past actions it reads
    history_fields: tuple[str, ...] = ()

    def __init__(self, sizes: PrefixSizes) -> None:
        super().__init__()
        self.sizes = sizes

    @property
    def dim(self) -> int | None:
        """The prefix tokens' width ``d_a`` (``None`` without a prefix)."""
        return None if self.output is None else self.sizes.model_dim


class NoPrefix(Prefix):
    """``prefix="none"`` (-AED): no stages, nothing prepended (the Fast-WAM baseline)."""

    def __init__(self, sizes: PrefixSizes, action_encoding: ActionEncoding, memory_source: type) -> None:
        super().__init__(sizes)

    def forward(self, td: TensorDictBase, history_keys: list[NestedKey], history: torch.Tensor,
                embed_video: EmbedVideo) -> dict[str, torch.Tensor]:
        return {}


class ActionOnlyPrefix(Prefix):
    """``prefix="action_only"`` (-VC): ``f*`` (Eq. 4) is the prefix, without visual conditioning."""

    output = "f_star"

    def __init__(self, sizes: PrefixSizes, action_encoding: ActionEncoding, memory_source: type) -> None:
        super().__init__(sizes)
        self.encoding, self.history_fields = action_encoding, action_encoding.fields
        self.action_encoder = action_encoding.build(sizes)

    def forward(self, td: TensorDictBase, history_keys: list[NestedKey], history: torch.Tensor,
                embed_video: EmbedVideo) -> dict[str, torch.Tensor]:
        inputs = self.encoding.read(td, history_keys, history.shape[0], self.sizes, history.dtype)
        return {"f_star": self.action_encoder(*inputs)}


def _dictionary_encoder(sizes: PrefixSizes) -> DictionaryEncoder:
    return DictionaryEncoder(sizes.model_dim, sizes.aed_heads, sizes.encoder_blocks, mlp_ratio=sizes.mlp_ratio)


class VisionOnlyPrefix(Prefix):
    """``prefix="vision_only"``: learned queries ``[V, d_a]`` in place of ``f*``, through ``E`` (Eq. 6)."""

    output = "e_v"

    def __init__(self, sizes: PrefixSizes, action_encoding: ActionEncoding, memory_source: type) -> None:
        super().__init__(sizes)
        self.queries = nn.Parameter(position_table(sizes.intervals, sizes.model_dim))
        self.memory = memory_source(sizes)
        self.dictionary_encoder = _dictionary_encoder(sizes)

    def reset_parameters(self) -> None:
        """Re-draw the queries (the memory and the encoder reset themselves)."""
        redraw_(self.queries, position_table(*self.queries.shape))

    def forward(self, td: TensorDictBase, history_keys: list[NestedKey], history: torch.Tensor,
                embed_video: EmbedVideo) -> dict[str, torch.Tensor]:
        queries = self.queries.expand(history.shape[0], -1, -1)
        return {"e_v": self.dictionary_encoder(queries, self.memory(history, embed_video))}


class AEDPrefix(Prefix):
    """``prefix="aed"``, the paper: ``f*`` (Eqs. 3-4), visually conditioned ``e_v = E(f*, z_hat_v^h)`` (Eqs. 5-6)."""

    output = "e_v"

    def __init__(self, sizes: PrefixSizes, action_encoding: ActionEncoding, memory_source: type) -> None:
        super().__init__(sizes)
        self.encoding, self.history_fields = action_encoding, action_encoding.fields
        self.action_encoder = action_encoding.build(sizes)
        self.memory = memory_source(sizes)
        self.dictionary_encoder = _dictionary_encoder(sizes)

    def forward(self, td: TensorDictBase, history_keys: list[NestedKey], history: torch.Tensor,
                embed_video: EmbedVideo) -> dict[str, torch.Tensor]:
        inputs = self.encoding.read(td, history_keys, history.shape[0], self.sizes, history.dtype)
        f_star = self.action_encoder(*inputs)
        return {"f_star": f_star, "e_v": self.dictionary_encoder(f_star, self.memory(history, embed_video))}


#: What the prefix holds (App. H.5): the paper's AED, -VC, vision only, -AED.
PREFIXES: dict[str, type[Prefix]] = {
    "aed": AEDPrefix,
    "action_only": ActionOnlyPrefix,
    "vision_only": VisionOnlyPrefix,
    "none": NoPrefix,
}
