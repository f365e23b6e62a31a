"""The assembled AED world action model (paper Sec. 3, Alg. 1)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from aed_rl import keys as K
from aed_rl.config import ModelConfig
from aed_rl.modules._checks import get_input
from aed_rl.modules._init import modulation_table, position_table, redraw_
from aed_rl.modules.dictionary import ActionExperienceDictionary
from aed_rl.modules.dictionary_encoder import DictionaryEncoder
from aed_rl.modules.experts import (
    ACTION, FIRST_FRAME, FUTURE_VIDEO, PREFIX, KVCache, MixtureOfTransformers, Stream, joint_mask,
)
from aed_rl.modules.mlp_action_encoder import MLPActionEncoder
from aed_rl.modules.transition import TransitionPredictor
from aed_rl.modules.visual_memory import VisualMemoryCompressor

__all__ = [
    "AEDWorldActionModel",
    "ModelKeys",
    "InferenceCache",
    "PREFIX_MODES",
    "INJECTION_MODES",
    "ACTION_ENCODINGS",
    "MEMORY_SOURCES",
    "STATE_CONDITIONINGS",
]

#: ``aed``: the paper (dictionary + visual conditioning); ``action_only``: f*
#: directly, no visual conditioning (-VC); ``vision_only``: learned queries
#: conditioned on the visual memory, no dictionary; ``none``: no prefix (-AED).
PREFIX_MODES = ("aed", "action_only", "vision_only", "none")
#: ``prefix``: prepend the V tokens; ``cross_attention``: residual cross-attention in every action layer.
INJECTION_MODES = ("prefix", "cross_attention")
#: ``tokens``: FAST ids -> dictionary (Agg->Tok, Tok->Agg); ``mlp``: aggregated actions -> MLP.
ACTION_ENCODINGS = ("tokens", "mlp")
#: What the visual memory compresses: ``latent``: the VAE latents plus learned
#: frame/patch positions (App. C.1: "historical visual features are extracted
#: by the VAE"); ``video_tokens``: the video expert's embedded ``d_v`` tokens
#: (Eq. 5's ``z_v^h in R^{R x d_v}``), ~``d_v / c_z`` times costlier.
MEMORY_SOURCES = ("latent", "video_tokens")
#: Where the proprio enters: ``token``: one context token (the paper's conditioning); ``token+actions``:
#: also a learned projection added to every action token, so the action expert reads the state (the
#: goal, in Meta-World) directly, as a diffusion policy's global conditioning does.
STATE_CONDITIONINGS = ("token", "token+actions")


@dataclass
class ModelKeys:
    """TensorDict keys of :class:`AEDWorldActionModel` (defaults from :mod:`aed_rl.keys`)."""

    history_latent: NestedKey = K.HISTORY_LATENT_KEY
    noisy_latent: NestedKey = K.NOISY_LATENT_KEY
    video_tau: NestedKey = K.VIDEO_TAU_KEY
    noisy_action: NestedKey = K.NOISY_ACTION_KEY
    action_tau: NestedKey = K.ACTION_TAU_KEY
    state: NestedKey = K.STATE_KEY
    instruction_embedding: NestedKey = K.INSTRUCTION_EMBEDDING_KEY
    token_ids: NestedKey = K.TOKEN_IDS_KEY
    token_mask: NestedKey = K.TOKEN_MASK_KEY
    aggregated_action: NestedKey = K.AGGREGATED_ACTION_KEY
    action_velocity: NestedKey = K.ACTION_VELOCITY_KEY
    video_velocity: NestedKey = K.VIDEO_VELOCITY_KEY
    action_hidden: NestedKey = K.ACTION_HIDDEN_KEY
    prefix: NestedKey = K.CONDITIONED_EMBEDDING_KEY


@dataclass
class InferenceCache:
    """What stays fixed over the K Euler steps: per-layer K/V of the first frame and prefix, the conditioning.

    The prefix rides along the first Euler step (it never sees the actions, so
    its K/V are the same either way) and is cached there: one pass through
    the action layers fewer per chunk.
    """

    kv: KVCache
    context: torch.Tensor
    injected: torch.Tensor | None
    #: ``(e_v [B, V, d_a], its tau=0 modulation)`` until the first step has cached its K/V
    pending_prefix: tuple[torch.Tensor, torch.Tensor] | None = None
    #: what every action token gets added besides its position: ``[B, 1, d_a]``, or ``0.0``
    action_offset: torch.Tensor | float = 0.0


class OutputHead(nn.Module):
    """adaLN-modulated final norm + linear read-out (Wan2.2 head)."""

    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Parameter(modulation_table(2, dim))
        self.linear = nn.Linear(dim, out_dim)

    def reset_parameters(self) -> None:
        """Re-draw the modulation (the linear resets itself)."""
        redraw_(self.modulation, modulation_table(2, self.modulation.shape[-1]))

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> torch.Tensor:
        shift, scale = (self.modulation + t_emb[:, None]).unbind(1)
        return self.linear(self.norm(x) * (1 + scale[:, None]) + shift[:, None])


class AEDWorldActionModel(TensorDictModuleBase):
    """Video expert + action expert (mixture of transformers) with the AED prefix.

    Alg. 1 steps 1-2: ``f* = AED(ids)`` (Eqs. 2-4), ``e_v = E(f*, memory(z_v^h))``
    (Eqs. 5-6), ``a* = [e_v ; a_n]`` into the action expert (Eq. 6), prefix
    tokens modulated at ``tau = 0``; both experts predict the flow velocity
    ``eps - x`` of Eq. 2.

    Training forward (one call = both flow-matching predictions):

    - reads ``history_latent [B, V+1, R, c_z]`` (index ``V`` = current frame
      ``t``, the clean first-frame video tokens; all ``V+1`` frames feed the
      visual memory), ``noisy_latent [B, V, R, c_z]``, ``video_tau [B]``,
      ``noisy_action [B, H, d_f]``, ``action_tau [B]``, ``state [B, d_s]``,
      ``instruction_embedding [B, T_c, d_c]``, and ``token_ids``/``token_mask``
      ``[B, V, M]`` (``aggregated_action [B, V, d_f]`` with ``action_encoding="mlp"``);
    - writes ``action_velocity [B, H, d_f]``, ``video_velocity [B, V, R, c_z]``,
      ``action_hidden [B, H, d_a]`` (final hidden states of the action tokens,
      the MT loss's ``u``) and, with a prefix, ``prefix`` = ``e_v [B, V, d_a]``;
    - raises ``ValueError`` naming the key for a missing input, a wrong shape,
      a float input of another dtype than the parameters' (:attr:`param_dtype`)
      or token ids that are not int64/int32.

    Inference (:class:`~aed_rl.modules.FlowMatchingSampler`) uses
    :meth:`prefill` once per chunk and :meth:`cached_action_velocity` per Euler step.

    Keyword Args:
        action_dim: ``d_f``. state_dim: ``d_s``. latent_channels: ``c_z``.
        latent_tokens: ``R``. vocab_size: dictionary entries ``N`` (tokenizer's
        ``vocab_size``). text_dim: ``d_c``. transition_dim: ``d_z`` of the MT
        targets (builds ``transition_predictor``; ``None``: none).
        model_dim: ``d_a``. video_dim: ``d_v``. layers, heads, head_dim: experts.
        aed_heads: ``psi``. memory_queries: ``L``. memory_blocks, encoder_blocks,
        transition_blocks: block counts. intervals: ``V``. horizon: ``H``.
        mlp_ratio: FFN expansion.
        prefix: one of :data:`PREFIX_MODES`. injection: one of :data:`INJECTION_MODES`.
        action_encoding: one of :data:`ACTION_ENCODINGS`. memory_source: one of :data:`MEMORY_SOURCES`.
        state_conditioning: one of :data:`STATE_CONDITIONINGS`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys as K
        >>> from aed_rl.config import get_preset
        >>> cfg = get_preset("tiny")
        >>> model = AEDWorldActionModel.from_config(cfg, action_dim=4, state_dim=5, latent_channels=8,
        ...     latent_tokens=6, vocab_size=64, text_dim=12, transition_dim=16)
        >>> B, V, H = 2, cfg.intervals, cfg.horizon
        >>> td = TensorDict({K.HISTORY_LATENT_KEY: torch.randn(B, V + 1, 6, 8),
        ...     K.NOISY_LATENT_KEY: torch.randn(B, V, 6, 8), K.VIDEO_TAU_KEY: torch.rand(B),
        ...     K.NOISY_ACTION_KEY: torch.randn(B, H, 4), K.ACTION_TAU_KEY: torch.rand(B),
        ...     K.STATE_KEY: torch.randn(B, 5), K.INSTRUCTION_EMBEDDING_KEY: torch.randn(B, 3, 12),
        ...     K.TOKEN_IDS_KEY: torch.randint(0, 64, (B, V, 8)),
        ...     K.TOKEN_MASK_KEY: torch.ones(B, V, 8, dtype=torch.bool)}, batch_size=[B])
        >>> model(td)[K.ACTION_VELOCITY_KEY].shape
        torch.Size([2, 8, 4])
    """

    #: The architecture switches (keyword -> allowed values); a config's ``[model]`` switches are these.
    SWITCHES: dict[str, tuple[str, ...]] = {
        "prefix": PREFIX_MODES, "injection": INJECTION_MODES, "action_encoding": ACTION_ENCODINGS,
        "memory_source": MEMORY_SOURCES, "state_conditioning": STATE_CONDITIONINGS,
    }

    def __init__(
        self,
        *,
        action_dim: int,
        state_dim: int,
        latent_channels: int,
        latent_tokens: int,
        vocab_size: int,
        text_dim: int,
        transition_dim: int | None,
        model_dim: int,
        video_dim: int,
        layers: int,
        heads: int,
        head_dim: int,
        aed_heads: int,
        memory_queries: int,
        memory_blocks: int = 2,
        encoder_blocks: int = 1,
        transition_blocks: int = 3,
        intervals: int = 8,
        horizon: int = 32,
        mlp_ratio: float = 4.0,
        prefix: str = "aed",
        injection: str = "prefix",
        action_encoding: str = "tokens",
        memory_source: str = "latent",
        state_conditioning: str = "token",
    ) -> None:
        super().__init__()
        chosen = dict(prefix=prefix, injection=injection, action_encoding=action_encoding,
                      memory_source=memory_source, state_conditioning=state_conditioning)
        for name, value in chosen.items():
            if value not in (allowed := self.SWITCHES[name]):
                raise ValueError(f"AEDWorldActionModel: {name}={value!r}; expected one of {allowed}")
        if model_dim % aed_heads:
            raise ValueError(f"AEDWorldActionModel: model_dim={model_dim} must be divisible by aed_heads={aed_heads}")
        self.action_dim, self.state_dim, self.text_dim = action_dim, state_dim, text_dim
        self.latent_channels, self.latent_tokens = latent_channels, latent_tokens
        self.model_dim, self.video_dim = model_dim, video_dim
        self.intervals, self.horizon = intervals, horizon
        self.prefix_mode, self.injection, self.action_encoding = prefix, injection, action_encoding
        self.memory_source = memory_source
        self.keys = ModelKeys()

        # Embeddings: latents -> d_v with spatial + frame positions: current frame, then the V
        # future ones; the V past frames come first when they too are video tokens.
        self.video_embed = nn.Linear(latent_channels, video_dim)
        self.spatial_pos = nn.Parameter(position_table(latent_tokens, video_dim))
        self._current = intervals if memory_source == "video_tokens" else 0
        self.frame_pos = nn.Parameter(position_table(self._current + intervals + 1, video_dim))
        self.action_embed = nn.Linear(action_dim, model_dim)
        self.action_pos = nn.Parameter(position_table(horizon, model_dim))
        self.state_embed = nn.Linear(state_dim, text_dim)  # proprio: one extra conditioning token
        self.state_to_actions = nn.Linear(state_dim, model_dim) if state_conditioning == "token+actions" else None

        uses_actions = prefix in ("aed", "action_only")
        uses_vision = prefix in ("aed", "vision_only")
        self.action_encoder: nn.Module | None = None
        if uses_actions and action_encoding == "tokens":
            self.action_encoder = ActionExperienceDictionary(vocab_size, model_dim, intervals)
        elif uses_actions:
            self.action_encoder = MLPActionEncoder(action_dim, model_dim, intervals)
        self.vision_queries = nn.Parameter(position_table(intervals, model_dim)) if prefix == "vision_only" else None
        self.visual_memory = self.memory_pos = None
        if uses_vision:
            token_dim = latent_channels if memory_source == "latent" else video_dim
            self.visual_memory = VisualMemoryCompressor(
                model_dim, token_dim, memory_queries, aed_heads, memory_blocks, mlp_ratio=mlp_ratio
            )
            if memory_source == "latent":  # frame and patch positions in latent space
                self.memory_pos = nn.Parameter(position_table(intervals + 1, latent_tokens, latent_channels))
        self.dictionary_encoder = (
            DictionaryEncoder(model_dim, aed_heads, encoder_blocks, mlp_ratio=mlp_ratio) if uses_vision else None
        )
        cross = prefix != "none" and injection == "cross_attention"
        self.mot = MixtureOfTransformers(
            video_dim, model_dim, layers=layers, heads=heads, head_dim=head_dim, context_dim=text_dim,
            mlp_ratio=mlp_ratio, injection_dim=model_dim if cross else None,
        )
        self.video_head = OutputHead(video_dim, latent_channels)
        self.action_head = OutputHead(model_dim, action_dim)
        self.transition_predictor = (
            TransitionPredictor(feature_dim=transition_dim, hidden_dim=model_dim, heads=aed_heads, blocks=transition_blocks)
            if transition_dim is not None else None
        )

    @property
    def param_dtype(self) -> torch.dtype:
        """The parameters' dtype: every float input must have it (else a ``ValueError`` naming the key)."""
        return self.action_embed.weight.dtype

    def reset_parameters(self) -> None:
        """Re-draw the model's own positional and query tables (its layers reset themselves; all of it:
        :func:`~aed_rl.modules.reinitialize`)."""
        for table in (self.spatial_pos, self.frame_pos, self.action_pos, self.vision_queries, self.memory_pos):
            if table is not None:
                redraw_(table, position_table(*table.shape))

    @classmethod
    def from_config(cls, cfg: ModelConfig, *, action_dim: int, state_dim: int, latent_channels: int,
                    latent_tokens: int, text_dim: int, vocab_size: int | None = None,
                    transition_dim: int | None = None, **switches) -> "AEDWorldActionModel":
        """Build from a preset; data-dependent sizes come as arguments (``vocab_size`` defaults to ``cfg.dictionary_size``)."""
        return cls(
            action_dim=action_dim, state_dim=state_dim, latent_channels=latent_channels, latent_tokens=latent_tokens,
            vocab_size=cfg.dictionary_size if vocab_size is None else vocab_size, text_dim=text_dim,
            transition_dim=transition_dim, model_dim=cfg.model_dim, video_dim=cfg.video_dim, layers=cfg.layers,
            heads=cfg.heads, head_dim=cfg.head_dim, aed_heads=cfg.aed_heads, memory_queries=cfg.memory_queries,
            memory_blocks=cfg.memory_blocks, encoder_blocks=cfg.encoder_blocks,
            transition_blocks=cfg.transition_blocks, intervals=cfg.intervals, horizon=cfg.horizon,
            mlp_ratio=cfg.mlp_ratio, **switches,
        )

    # -- keys ------------------------------------------------------------------------------------
    def set_keys(self, **changes: NestedKey) -> "AEDWorldActionModel":
        """Rename input/output keys (fields of :class:`ModelKeys`)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(ModelKeys)}
        if unknown:
            raise ValueError(f"set_keys: unknown keys {sorted(unknown)}; expected fields of ModelKeys")
        self.keys = dataclasses.replace(self.keys, **changes)
        return self

    @property
    def history_keys(self) -> list[NestedKey]:
        """The dictionary input (the past actions, encoded): none without an action encoder (-AED,
        vision-only), the aggregated endpoints for the MLP encoding, else the FAST ids and mask."""
        k = self.keys
        if self.action_encoder is None:
            return []
        return [k.aggregated_action] if self.action_encoding == "mlp" else [k.token_ids, k.token_mask]

    @property
    def condition_keys(self) -> list[NestedKey]:
        """Inputs needed to condition the action expert (inference inputs)."""
        k = self.keys
        return [k.history_latent, k.state, k.instruction_embedding, *self.history_keys]

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.keys
        return self.condition_keys + [k.noisy_latent, k.video_tau, k.noisy_action, k.action_tau]

    @property
    def out_keys(self) -> list[NestedKey]:
        k = self.keys
        out = [k.action_velocity, k.video_velocity, k.action_hidden]
        return out + ([k.prefix] if self.prefix_mode != "none" else [])

    # -- building blocks ----------------------------------------------------------------------
    def _embed_video(self, latents: torch.Tensor, first_frame: int) -> torch.Tensor:
        """``latents [B, F, R, c_z]`` -> ``[B, F, R, d_v]`` with positions of frames ``first_frame..``."""
        frames = self.frame_pos[first_frame : first_frame + latents.shape[1]]
        return self.video_embed(latents) + self.spatial_pos + frames[:, None]

    def _conditioning(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None,
                                                         torch.Tensor | float]:
        """-> (first-frame video tokens ``[B, R, d_v]``, context ``[B, T_c+1, d_c]``, ``e_v [B, V, d_a]`` or
        ``None``, the action tokens' state offset ``[B, 1, d_a]`` or ``0.0``)."""
        k, V, R, dtype = self.keys, self.intervals, self.latent_tokens, self.param_dtype
        history = get_input(td, k.history_latent, ("B", V + 1, R, self.latent_channels), dtype)
        B = history.shape[0]
        state = get_input(td, k.state, (B, self.state_dim), dtype)
        text = get_input(td, k.instruction_embedding, (B, "T_c", self.text_dim), dtype)
        context = torch.cat([text, self.state_embed(state)[:, None]], dim=1)
        # only the current frame enters the video expert; the rest feed the memory
        history_tokens = self._embed_video(history, 0) if self.memory_source == "video_tokens" else None
        first = history_tokens[:, V] if history_tokens is not None else self._embed_video(history[:, V:], 0)[:, 0]
        stages = self._prefix_stages(td, history, history_tokens)
        offset = self.state_to_actions(state)[:, None] if self.state_to_actions is not None else 0.0
        return first, context, stages.get("e_v", stages.get("f_star")), offset

    def _prefix_stages(self, td: TensorDictBase, history: torch.Tensor,
                       history_tokens: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """``{"f_star": [B, V, d_a], "e_v": [B, V, d_a]}``, the entries this model's prefix mode computes."""
        k, V, B = self.keys, self.intervals, history.shape[0]
        stages = {}
        if self.action_encoder is not None:
            if self.action_encoding == "mlp":
                stages["f_star"] = self.action_encoder(
                    get_input(td, k.aggregated_action, (B, V, self.action_dim), self.param_dtype))
            else:
                ids = get_input(td, k.token_ids, (B, V, "M"), (torch.int64, torch.int32))
                stages["f_star"] = self.action_encoder(ids, get_input(td, k.token_mask, tuple(ids.shape)))
        if self.visual_memory is not None:
            source = history + self.memory_pos if self.memory_source == "latent" else history_tokens
            memory = self.visual_memory(source.flatten(1, 2))
            queries = stages["f_star"] if "f_star" in stages else self.vision_queries.expand(B, -1, -1)
            stages["e_v"] = self.dictionary_encoder(queries, memory)
        return stages

    def prefix_stages(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """The AED prefix stage by stage on windows, without running the experts (for analyses).

        Reads the conditioning keys (:attr:`condition_keys`) and returns, for
        the stages this model's ``prefix`` mode has (none for ``"none"``):

        - ``"content"``: the action content embeddings ``W mean_l D(zeta_j[l])``,
          paper Eq. 3 before the position ``p_j`` (App. F.1), ``[B, V, d_a]``
          (``MLP(a_hat[j])`` with ``action_encoding="mlp"``);
        - ``"f_star"``: ``f*`` of Eq. 4 (content plus ``p_j``), ``[B, V, d_a]``;
        - ``"e_v"``: the visually conditioned ``e_v = E(f*, z_hat_v^h)`` of Eq. 6,
          ``[B, V, d_a]`` — the prefix that :meth:`forward` feeds the action expert.
        """
        V = self.intervals
        history = get_input(tensordict, self.keys.history_latent,
                            ("B", V + 1, self.latent_tokens, self.latent_channels), self.param_dtype)
        history_tokens = self._embed_video(history, 0) if self.memory_source == "video_tokens" else None
        stages = self._prefix_stages(tensordict, history, history_tokens)
        if "f_star" in stages:
            stages["content"] = stages["f_star"] - self.action_encoder.position
        return stages

    def embed_actions(self, noisy_action: torch.Tensor, offset: torch.Tensor | float) -> torch.Tensor:
        """``noisy_action [B, H, d_f]`` -> action tokens ``[B, H, d_a]``: embedding, position and the state offset."""
        return self.action_embed(noisy_action) + self.action_pos + offset

    def _action_stream(self, noisy_action: torch.Tensor, tau: torch.Tensor, prefix: torch.Tensor | None,
                       offset: torch.Tensor | float) -> Stream:
        x = self.embed_actions(noisy_action, offset)
        mod = self.mot.action_time(tau)[1]
        if prefix is not None and self.injection == "prefix":
            zero = self.mot.action_time(torch.zeros_like(tau))[1]  # prefix tokens are clean: tau = 0
            return Stream(torch.cat([prefix, x], 1), [(PREFIX, self.intervals), (ACTION, self.horizon)], [zero, mod])
        return Stream(x, [(ACTION, self.horizon)], [mod])

    def _injected(self, prefix: torch.Tensor | None) -> torch.Tensor | None:
        return prefix if self.injection == "cross_attention" else None

    # -- training ---------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Joint flow-matching predictions; see the class docstring for keys and shapes."""
        k, V, R, H, dtype = self.keys, self.intervals, self.latent_tokens, self.horizon, self.param_dtype
        first, context, prefix, offset = self._conditioning(tensordict)
        B = first.shape[0]
        noisy_latent = get_input(tensordict, k.noisy_latent, (B, V, R, self.latent_channels), dtype)
        video_tau = get_input(tensordict, k.video_tau, (B,), dtype)
        noisy_action = get_input(tensordict, k.noisy_action, (B, H, self.action_dim), dtype)
        action_tau = get_input(tensordict, k.action_tau, (B,), dtype)

        future = self._embed_video(noisy_latent, self._current + 1).flatten(1, 2)
        v_emb, v_mod = self.mot.video_time(video_tau)
        v_zero = self.mot.video_time(torch.zeros_like(video_tau))[1]  # the clean first frame: tau = 0
        video = Stream(torch.cat([first, future], 1), [(FIRST_FRAME, R), (FUTURE_VIDEO, V * R)], [v_zero, v_mod])
        action = self._action_stream(noisy_action, action_tau, prefix, offset)
        xv, xa, _ = self.mot(video, action, context, injected=self._injected(prefix))

        hidden = xa[:, -H:]
        a_emb = self.mot.action_time(action_tau)[0]
        tensordict.set(k.action_velocity, self.action_head(hidden, a_emb))
        tensordict.set(k.video_velocity, self.video_head(xv[:, R:], v_emb).unflatten(1, (V, R)))
        tensordict.set(k.action_hidden, hidden)
        if prefix is not None:
            tensordict.set(k.prefix, prefix)
        return tensordict

    # -- inference --------------------------------------------------------------------------------
    def prefill(self, tensordict: TensorDictBase) -> InferenceCache:
        """Run the video expert once on the clean current frame and cache its per-layer K/V (and the conditioning)."""
        first, context, prefix, offset = self._conditioning(tensordict)
        B = first.shape[0]
        v_zero = self.mot.video_time(torch.zeros(B, device=first.device))[1]
        video = Stream(first, [(FIRST_FRAME, self.latent_tokens)], [v_zero])
        _, _, kv = self.mot(video, None, context, return_cache=True)
        pending = None
        if prefix is not None and self.injection == "prefix":
            pending = (prefix, self.mot.action_time(torch.zeros(B, device=first.device))[1])
        return InferenceCache(kv=kv, context=context, injected=self._injected(prefix), pending_prefix=pending,
                              action_offset=offset)

    def cached_action_velocity(self, cache: InferenceCache, noisy_action: torch.Tensor, tau: torch.Tensor, *,
                               time: tuple[torch.Tensor, torch.Tensor] | None = None,
                               layer_mods: list[torch.Tensor] | None = None) -> torch.Tensor:
        """One Euler-step velocity ``[B, H, d_f]`` of ``noisy_action [B, H, d_f]`` at ``tau [B]``, from the cache.

        The first call also caches the prefix's K/V (``cache`` is updated in place).
        ``time``: ``self.mot.action_time(tau)`` if already computed (the sampler embeds its whole grid at once);
        ``layer_mods``: ``self.mot.step_modulations(time[1])`` if already computed (likewise).
        """
        emb, mod = self.mot.action_time(tau) if time is None else time
        x = self.embed_actions(noisy_action, cache.action_offset)
        if layer_mods is None:
            layer_mods = self.mot.step_modulations(mod)
        if cache.pending_prefix is None:
            xa, _ = self.mot.cached_action_step(x, layer_mods, cache.kv, injected=cache.injected)
            return self.action_head(xa, emb)
        # First step: the prefix rides along, modulated at tau = 0, and may not see the actions.
        prefix, zero = cache.pending_prefix
        B, V, H, d = prefix.shape[0], self.intervals, self.horizon, self.model_dim
        per_token = [
            torch.cat([z.unsqueeze(-2).expand(B, 6, V, d), m.unsqueeze(-2).expand(B, 6, H, d)], dim=-2)
            for z, m in zip(self.mot.step_modulations(zero), layer_mods)
        ]
        groups = torch.tensor([PREFIX] * V + [ACTION] * H, device=x.device)
        allowed = joint_mask(groups, torch.cat([cache.kv.groups, groups]))
        mask = torch.zeros(allowed.shape, dtype=x.dtype, device=x.device).masked_fill_(~allowed, float("-inf"))
        xa, kv = self.mot.cached_action_step(torch.cat([prefix, x], 1), per_token, cache.kv, injected=cache.injected,
                                             mask=mask, return_kv=True)
        cache.kv = KVCache(
            keys=[torch.cat([old, k[:, :, :V]], 2) for old, (k, _) in zip(cache.kv.keys, kv)],
            values=[torch.cat([old, v[:, :, :V]], 2) for old, (_, v) in zip(cache.kv.values, kv)],
            groups=torch.cat([cache.kv.groups, groups[:V]]),
            action_context=cache.kv.action_context,
        )
        cache.pending_prefix = None
        return self.action_head(xa[:, V:], emb)

    def action_velocity(self, tensordict: TensorDictBase, noisy_action: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """The same velocity recomputing everything (video expert, prefix) — the uncached reference."""
        first, context, prefix, offset = self._conditioning(tensordict)
        B = first.shape[0]
        v_zero = self.mot.video_time(torch.zeros(B, device=first.device))[1]
        video = Stream(first, [(FIRST_FRAME, self.latent_tokens)], [v_zero])
        action = self._action_stream(noisy_action, tau, prefix, offset)
        _, xa, _ = self.mot(video, action, context, injected=self._injected(prefix))
        return self.action_head(xa[:, -self.horizon:], self.mot.action_time(tau)[0])
