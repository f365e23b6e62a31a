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
from aed_rl.modules._checks import check_switch, get_input
from aed_rl.modules._init import modulation_table, position_table, redraw_
from aed_rl.modules.experts import (
    ACTION, FIRST_FRAME, FUTURE_VIDEO, KVCache, MixtureOfTransformers, Stream, joint_mask,
)
from aed_rl.modules.injections import INJECTIONS
from aed_rl.modules.prefixes import ACTION_ENCODINGS, MEMORY_SOURCES, PREFIXES, PrefixSizes
from aed_rl.modules.state_conditioning import STATE_CONDITIONINGS
from aed_rl.modules.transition import TRANSITION_INPUTS, TransitionPredictor

__all__ = ["AEDWorldActionModel", "ModelKeys", "InferenceCache", "LEGACY_PARAMETER_NAMES"]

#: Each architecture switch's registry: :mod:`aed_rl.modules.prefixes` (``prefix``, ``action_encoding``,
#: ``memory_source``), :mod:`aed_rl.modules.injections`, :mod:`aed_rl.modules.state_conditioning`,
#: :mod:`aed_rl.modules.transition` (``transition_inputs``).
_REGISTRIES = {"prefix": PREFIXES, "injection": INJECTIONS, "action_encoding": ACTION_ENCODINGS,
               "memory_source": MEMORY_SOURCES, "state_conditioning": STATE_CONDITIONINGS,
               "transition_inputs": TRANSITION_INPUTS}

#: ``(name before, name now)`` prefixes of the parameters that moved when the prefix became a module of its
#: own (``model.prefix``); a state_dict of the names before loads (a ``load_state_dict`` pre-hook renames them)
LEGACY_PARAMETER_NAMES = (
    ("action_encoder.", "prefix.action_encoder."),
    ("vision_queries", "prefix.queries"),
    ("visual_memory.", "prefix.memory.compressor."),
    ("memory_pos", "prefix.memory.positions"),
    ("dictionary_encoder.", "prefix.dictionary_encoder."),
)


def _rename_legacy_keys(module: nn.Module, state_dict: dict, prefix: str, *args) -> None:
    """``load_state_dict`` pre-hook: a checkpoint's prefix weights under their former names load."""
    for old, new in LEGACY_PARAMETER_NAMES:
        for key in [key for key in state_dict if key.startswith(prefix + old)]:
            state_dict[prefix + new + key[len(prefix + old):]] = state_dict.pop(key)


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
    """What stays fixed over the K Euler steps: per-layer K/V of the first frame and the prefix, the conditioning.

    The prefix rides along the first Euler step (it never sees the actions, so
    its K/V are the same either way) and is cached there: one pass through
    the action layers fewer per chunk.
    """

    kv: KVCache
    context: torch.Tensor
    injected: torch.Tensor | None
    #: the prefix tokens that lead the action stream (``e_v [B, V, d_a]`` at ``tau = 0``) until the first
    #: step has cached their K/V
    pending_prefix: Stream | None = None
    #: what every action token gets added besides its position: ``[B, 1, d_a]``, or ``0.0``
    action_offset: torch.Tensor | float = 0.0

    def repeat_interleave(self, n: int) -> "InferenceCache":
        """This cache for ``n`` chunks per observation: every per-sample tensor ``[B, ...]`` repeated to
        ``[B n, ...]`` (sample ``b`` at rows ``b n .. b n + n - 1``), as ``Tensor.repeat_interleave`` orders them."""

        def rep(t):
            return t.repeat_interleave(n, dim=0) if torch.is_tensor(t) else t

        kv = KVCache(keys=[rep(k) for k in self.kv.keys], values=[rep(v) for v in self.kv.values],
                     groups=self.kv.groups, action_context=[(rep(k), rep(v)) for k, v in self.kv.action_context])
        prefix = self.pending_prefix
        if prefix is not None:
            prefix = Stream(rep(prefix.x), prefix.segments, [rep(m) for m in prefix.mods])
        return InferenceCache(kv=kv, context=rep(self.context), injected=rep(self.injected), pending_prefix=prefix,
                              action_offset=rep(self.action_offset))


@dataclass
class Conditioning:
    """What the experts are conditioned on for a batch of windows (``AEDWorldActionModel._condition``)."""

    #: the clean current frame's video tokens ``[B, R, d_v]`` (group ``FIRST_FRAME``, at ``tau = 0``)
    first: Stream
    #: text and state tokens ``[B, T_c+1, d_c]``
    context: torch.Tensor
    #: the prefix ``e_v`` (``f*`` for ``action_only``) ``[B, V, d_a]``, or ``None``
    prefix: torch.Tensor | None
    #: the action stream's leading segment (the prefix injection's ``e_v`` at ``tau = 0``), or ``None``
    lead: Stream | None
    #: what every action layer cross-attends to (the cross-attention injection's ``e_v``), or ``None``
    injected: torch.Tensor | None
    #: what every action token gets added besides its position: ``[B, 1, d_a]``, or ``0.0``
    action_offset: torch.Tensor | float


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

    Alg. 1 steps 1-2: ``f* = AED(ids)`` (Eqs. 3-4), ``e_v = E(f*, memory(z_v^h))``
    (Eqs. 5-6), ``a* = [e_v ; a_n]`` into the action expert (Eq. 6), prefix
    tokens modulated at ``tau = 0`` (docs/design.md, "Prefix and its injection");
    both experts predict the flow velocity ``eps - x`` of Eq. 1. The switches
    pick one strategy each: what the prefix holds
    (:data:`~aed_rl.modules.prefixes.PREFIXES`, built with one of
    :data:`~aed_rl.modules.prefixes.ACTION_ENCODINGS` and
    :data:`~aed_rl.modules.prefixes.MEMORY_SOURCES`), how it enters the action
    expert (:data:`~aed_rl.modules.injections.INJECTIONS`) and where the state
    does (:data:`~aed_rl.modules.state_conditioning.STATE_CONDITIONINGS`).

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
        targets (builds ``transition_predictor``; ``None``: none). transition_tokens: ``B_z`` of the MT
        targets (needed by ``transition_inputs="reference"``, whose ``G`` has a position per token).
        model_dim: ``d_a``. video_dim: ``d_v``. layers, heads, head_dim: experts.
        aed_heads: ``psi``. memory_queries: ``L``. memory_blocks, encoder_blocks,
        transition_blocks: block counts. intervals: ``V``. horizon: ``H``.
        mlp_ratio: FFN expansion.
        prefix, injection, action_encoding, memory_source, state_conditioning, transition_inputs: the
        switches, one value each of :attr:`SWITCHES` (a ``ValueError`` naming the switch and its values
        otherwise).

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
    SWITCHES: dict[str, tuple[str, ...]] = {name: tuple(registry) for name, registry in _REGISTRIES.items()}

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
        transition_inputs: str = "paper",
        transition_tokens: int | None = None,
    ) -> None:
        super().__init__()
        chosen = dict(prefix=prefix, injection=injection, action_encoding=action_encoding,
                      memory_source=memory_source, state_conditioning=state_conditioning,
                      transition_inputs=transition_inputs)
        strategy = {name: check_switch("AEDWorldActionModel", name, value, _REGISTRIES[name])
                    for name, value in chosen.items()}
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
        self._current = intervals if strategy["memory_source"].video_embedded else 0
        self.frame_pos = nn.Parameter(position_table(self._current + intervals + 1, video_dim))
        self.action_embed = nn.Linear(action_dim, model_dim)
        self.action_pos = nn.Parameter(position_table(horizon, model_dim))
        self.state_embed = nn.Linear(state_dim, text_dim)  # proprio: one extra conditioning token
        self.state_to_actions = strategy["state_conditioning"](state_dim, model_dim)

        sizes = PrefixSizes(
            action_dim=action_dim, latent_channels=latent_channels, latent_tokens=latent_tokens, video_dim=video_dim,
            vocab_size=vocab_size, model_dim=model_dim, aed_heads=aed_heads, memory_queries=memory_queries,
            memory_blocks=memory_blocks, encoder_blocks=encoder_blocks, intervals=intervals, mlp_ratio=mlp_ratio,
        )
        self.prefix = strategy["prefix"](sizes, strategy["action_encoding"], strategy["memory_source"])
        self.injector = strategy["injection"]
        self.mot = MixtureOfTransformers(
            video_dim, model_dim, layers=layers, heads=heads, head_dim=head_dim, context_dim=text_dim,
            mlp_ratio=mlp_ratio, injection_dim=self.injector.injection_dim(self.prefix.dim),
        )
        self.video_head = OutputHead(video_dim, latent_channels)
        self.action_head = OutputHead(model_dim, action_dim)
        self.transition_predictor = None
        if transition_dim is not None:
            positions = None
            if strategy["transition_inputs"]:
                if transition_tokens is None:
                    raise ValueError("AEDWorldActionModel: transition_inputs='reference' needs transition_tokens (B_z)")
                positions = (transition_tokens, horizon)
            self.transition_predictor = TransitionPredictor(feature_dim=transition_dim, hidden_dim=model_dim,
                                                            heads=aed_heads, blocks=transition_blocks,
                                                            positions=positions)
        self.register_load_state_dict_pre_hook(_rename_legacy_keys)

    @property
    def param_dtype(self) -> torch.dtype:
        """The parameters' dtype: every float input must have it (else a ``ValueError`` naming the key)."""
        return self.action_embed.weight.dtype

    def reset_parameters(self) -> None:
        """Re-draw the model's own positional tables (its layers and prefix reset themselves; all of it:
        :func:`~aed_rl.modules.reinitialize`)."""
        for table in (self.spatial_pos, self.frame_pos, self.action_pos):
            redraw_(table, position_table(*table.shape))

    @classmethod
    def from_config(cls, cfg: ModelConfig, *, action_dim: int, state_dim: int, latent_channels: int,
                    latent_tokens: int, text_dim: int, vocab_size: int | None = None,
                    transition_dim: int | None = None, transition_tokens: int | None = None,
                    **switches) -> "AEDWorldActionModel":
        """Build from a preset; data-dependent sizes come as arguments (``vocab_size`` defaults to ``cfg.dictionary_size``)."""
        return cls(
            action_dim=action_dim, state_dim=state_dim, latent_channels=latent_channels, latent_tokens=latent_tokens,
            vocab_size=cfg.dictionary_size if vocab_size is None else vocab_size, text_dim=text_dim,
            transition_dim=transition_dim, transition_tokens=transition_tokens, model_dim=cfg.model_dim,
            video_dim=cfg.video_dim, layers=cfg.layers,
            heads=cfg.heads, head_dim=cfg.head_dim, aed_heads=cfg.aed_heads, memory_queries=cfg.memory_queries,
            memory_blocks=cfg.memory_blocks, encoder_blocks=cfg.encoder_blocks,
            transition_blocks=cfg.transition_blocks, intervals=cfg.intervals, horizon=cfg.horizon,
            mlp_ratio=cfg.mlp_ratio, **switches,
        )

    # -- the prefix's parts (``None`` where this model's prefix has none) ------------------------------------
    @property
    def action_encoder(self) -> nn.Module | None:
        """The past actions -> ``f*`` (:class:`~aed_rl.modules.ActionExperienceDictionary` or
        :class:`~aed_rl.modules.MLPActionEncoder`)."""
        return getattr(self.prefix, "action_encoder", None)

    @property
    def reads_token_ids(self) -> bool:
        """Whether the prefix looks up dictionary rows by FAST ids (so a policy needs the tokenizer); False for
        the MLP encoding of the endpoints and for a prefix without past actions."""
        return self.action_encoder is not None and self.action_encoding != "mlp"

    @property
    def vision_queries(self) -> nn.Parameter | None:
        """The ``vision_only`` prefix's learned queries ``[V, d_a]``."""
        return getattr(self.prefix, "queries", None)

    @property
    def visual_memory(self) -> nn.Module | None:
        """The :class:`~aed_rl.modules.VisualMemoryCompressor` (Eq. 5)."""
        memory = getattr(self.prefix, "memory", None)
        return None if memory is None else memory.compressor

    @property
    def memory_pos(self) -> nn.Parameter | None:
        """The latent memory's learned frame and patch positions ``[V+1, R, c_z]``."""
        return getattr(getattr(self.prefix, "memory", None), "positions", None)

    @property
    def dictionary_encoder(self) -> nn.Module | None:
        """The :class:`~aed_rl.modules.DictionaryEncoder` ``E`` (Eq. 6)."""
        return getattr(self.prefix, "dictionary_encoder", None)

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
        return [getattr(self.keys, name) for name in self.prefix.history_fields]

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
        return out + ([k.prefix] if self.prefix.output is not None else [])

    # -- building blocks ----------------------------------------------------------------------
    def _embed_video(self, latents: torch.Tensor, first_frame: int = 0) -> torch.Tensor:
        """``latents [B, F, R, c_z]`` -> ``[B, F, R, d_v]`` with positions of frames ``first_frame..``."""
        frames = self.frame_pos[first_frame : first_frame + latents.shape[1]]
        return self.video_embed(latents) + self.spatial_pos + frames[:, None]

    def _history(self, td: TensorDictBase) -> torch.Tensor:
        return get_input(td, self.keys.history_latent, ("B", self.intervals + 1, self.latent_tokens,
                                                        self.latent_channels), self.param_dtype)

    def _prefix_stages(self, td: TensorDictBase, history: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.prefix(td, self.history_keys, history, self._embed_video)

    def _condition(self, td: TensorDictBase) -> Conditioning:
        """The conditioning inputs (:attr:`condition_keys`) -> what the experts read (:class:`Conditioning`)."""
        k, V, R, dtype = self.keys, self.intervals, self.latent_tokens, self.param_dtype
        history = self._history(td)
        B = history.shape[0]
        state = get_input(td, k.state, (B, self.state_dim), dtype)
        text = get_input(td, k.instruction_embedding, (B, "T_c", self.text_dim), dtype)
        context = torch.cat([text, self.state_embed(state)[:, None]], dim=1)
        # only the current frame enters the video expert; the history feeds the prefix's memory
        clean = self.mot.video_time.clean(B)[1]
        first = Stream(self._embed_video(history[:, V:], self._current)[:, 0], [(FIRST_FRAME, R)], [clean])
        prefix = self._prefix_stages(td, history).get(self.prefix.output)
        lead, injected = self.injector.inputs(prefix, self.mot)
        offset = self.state_to_actions(state)[:, None] if self.state_to_actions is not None else 0.0
        return Conditioning(first, context, prefix, lead, injected, offset)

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
        stages = self._prefix_stages(tensordict, self._history(tensordict))
        if "f_star" in stages:
            stages["content"] = stages["f_star"] - self.action_encoder.position
        return stages

    def embed_actions(self, noisy_action: torch.Tensor, offset: torch.Tensor | float) -> torch.Tensor:
        """``noisy_action [B, H, d_f]`` -> action tokens ``[B, H, d_a]``: embedding, position and the state offset."""
        return self.action_embed(noisy_action) + self.action_pos + offset

    def _experts(self, cond: Conditioning, noisy_action: torch.Tensor, tau: torch.Tensor,
                 future: Stream | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Both experts on ``[first frame ; future]`` and ``[lead ; noisy actions]`` -> the final video tokens
        ``[B, R (+ V R), d_v]``, the actions' final hidden states ``[B, H, d_a]`` and their ``t_emb [B, d_a]``."""
        emb, mod = self.mot.action_time(tau)
        actions = Stream(self.embed_actions(noisy_action, cond.action_offset), [(ACTION, self.horizon)], [mod])
        xv, xa, _ = self.mot(Stream.join(cond.first, future), Stream.join(cond.lead, actions), cond.context,
                             injected=cond.injected)
        return xv, xa[:, -self.horizon:], emb

    # -- training ---------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Joint flow-matching predictions; see the class docstring for keys and shapes."""
        k, V, R, H, dtype = self.keys, self.intervals, self.latent_tokens, self.horizon, self.param_dtype
        cond = self._condition(tensordict)
        B = cond.context.shape[0]
        noisy_latent = get_input(tensordict, k.noisy_latent, (B, V, R, self.latent_channels), dtype)
        video_tau = get_input(tensordict, k.video_tau, (B,), dtype)
        noisy_action = get_input(tensordict, k.noisy_action, (B, H, self.action_dim), dtype)
        action_tau = get_input(tensordict, k.action_tau, (B,), dtype)

        v_emb, v_mod = self.mot.video_time(video_tau)
        future = Stream(self._embed_video(noisy_latent, self._current + 1).flatten(1, 2), [(FUTURE_VIDEO, V * R)],
                        [v_mod])
        xv, hidden, a_emb = self._experts(cond, noisy_action, action_tau, future)
        tensordict.set(k.action_velocity, self.action_head(hidden, a_emb))
        tensordict.set(k.video_velocity, self.video_head(xv[:, R:], v_emb).unflatten(1, (V, R)))
        tensordict.set(k.action_hidden, hidden)
        if cond.prefix is not None:
            tensordict.set(k.prefix, cond.prefix)
        return tensordict

    # -- inference --------------------------------------------------------------------------------
    def prefill(self, tensordict: TensorDictBase) -> InferenceCache:
        """Run the video expert once on the clean current frame and cache its per-layer K/V (and the conditioning)."""
        cond = self._condition(tensordict)
        _, _, kv = self.mot(cond.first, None, cond.context, return_cache=True)
        return InferenceCache(kv=kv, context=cond.context, injected=cond.injected, pending_prefix=cond.lead,
                              action_offset=cond.action_offset)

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
            return self.action_head(self.mot.cached_action_step(x, layer_mods, cache.kv, injected=cache.injected)[0], emb)
        # First step: the prefix rides along, modulated at tau = 0 (per token), and may not see the actions.
        tokens = Stream.join(cache.pending_prefix, Stream(x, [(ACTION, self.horizon)], [mod]))
        B, (V, H) = x.shape[0], tokens.lengths
        per_token = [
            torch.cat([z.unsqueeze(-2).expand(B, -1, V, -1), m.unsqueeze(-2).expand(B, -1, H, -1)], dim=-2)
            for z, m in zip(self.mot.step_modulations(cache.pending_prefix.mods[0]), layer_mods)
        ]
        groups = tokens.groups()
        allowed = joint_mask(groups, torch.cat([cache.kv.groups, groups]))
        mask = torch.zeros(allowed.shape, dtype=x.dtype, device=x.device).masked_fill_(~allowed, float("-inf"))
        xa, kv = self.mot.cached_action_step(tokens.x, per_token, cache.kv, injected=cache.injected, mask=mask)
        new = KVCache(keys=[k for k, _ in kv], values=[v for _, v in kv], groups=groups)
        cache.kv, cache.pending_prefix = cache.kv.extended(new, V), None
        return self.action_head(xa[:, V:], emb)

    def action_velocity(self, tensordict: TensorDictBase, noisy_action: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """The same velocity recomputing everything (video expert, prefix) — the uncached reference."""
        _, hidden, emb = self._experts(self._condition(tensordict), noisy_action, tau)
        return self.action_head(hidden, emb)
