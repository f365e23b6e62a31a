"""``AEDPolicy``: the AED world action model as a receding-horizon TorchRL policy (paper Sec. 3.3, App. C.4)."""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from aed_rl import keys as K
from aed_rl.devices import CPU
from aed_rl.modules.aggregation import AggregationMode, HistoryActionAggregator
from aed_rl.modules.chunk_policy import ChunkPolicy
from aed_rl.modules.fast_tokenizer import FASTActionTokenizer
from aed_rl.modules.pretrained_fast_tokenizer import PretrainedFASTTokenizer
from aed_rl.modules.instruction import InstructionEncoder
from aed_rl.modules.sampler import FlowMatchingSampler
from aed_rl.modules.video_vae import ConvVideoVAE
from aed_rl.modules.world_action_model import AEDWorldActionModel

__all__ = ["AEDPolicy"]


class AEDPolicy(ChunkPolicy):
    """Predict an ``H``-step chunk, execute the first ``n``, replan; one history per env.

    The receding-horizon loop of :class:`~aed_rl.modules.ChunkPolicy` with a
    history: per env it keeps the last ``H_h`` executed (normalised) actions
    and the video latents of the last ``V k + 1`` frames, of which every
    ``k``-th feeds the model. At an episode start (``is_init`` or ``done``
    True, or the first call) the history is the current frame repeated and
    zero actions, and a new chunk is planned. Replanning runs only for the
    envs that need it. Under TorchRL's ``DETERMINISTIC`` (or ``MODE``/``MEAN``)
    exploration type the sampler starts from zero noise: same inputs, same actions.

    Frames on request (see :class:`~aed_rl.modules.ChunkPolicy`): a replan at episode step ``r`` reads
    the frames ``r, r - k, ..., r - H_h`` (``r = 0, n, 2n, ...``), so the frame of step ``t`` is read,
    encoded and requested iff ``t + j k`` is a multiple of ``n`` for some ``j`` in ``0..V``
    (:meth:`reads_frame`): with ``n = 10, k = 4`` every other frame, with ``n = 8, k = 4`` every 4th.
    The history slots of the other frames hold zeros and are never passed to the model.

    Reads ``image_key`` (``uint8 [*B, 3, S, W]``), ``state_key`` (``[*B, d_s]``)
    and the instruction (``instruction_key``, text) unless
    ``INSTRUCTION_EMBEDDING_KEY`` is present, and ``is_init`` (add TorchRL's
    ``InitTracker`` to the env: without it only a call that starts every
    episode is accepted, see :class:`~aed_rl.modules.ChunkPolicy`). Writes ``action_key``
    (``[*B, d_f]`` in env units: the min-max normalisation ``[-1, 1]`` is
    undone with ``action_low``/``action_high``), ``HISTORY_ACTION_KEY``
    (the normalised history the step saw) and ``PLAN_STEP_KEY``.

    Args:
        model: the trained world action model (eval mode is set).

    Keyword Args:
        vae: the frozen video VAE (frames -> latents).
        aggregator: history aggregation (paper Eq. 2; ``None`` if the model has no action prefix). Its
            ``mode`` (App. H.2) must match the tokenizer's: ``TOK_AGG`` (interval chunks) for a tokenizer
            of ``T = k`` steps, ``AGG_TOK`` (endpoints) for ``T = 1``; ``AGG_TOK`` or ``MLP`` for the MLP
            encoding.
        tokenizer: the fitted FAST tokenizer (``None`` for the MLP encoding or no prefix).
        instruction_encoder: text -> ``[n, T_c, d_c]``; or pass ``instruction_embedding``
            ``[T_c, d_c]`` used for every env.
        action_low, action_high: ``[d_f]`` bounds of the min-max normalisation.
        normalize_state: maps raw env state to the model's normalised state.
        history: ``H_h``. execute_steps: ``n``. steps: Euler steps ``K``.
        shift: ``tau`` shift. cached: use the K/V cache.
        request_frames: write ``FRAME_REQUEST_KEY`` (default True).
        image_key, state_key, instruction_key, action_key: env keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl.config import get_preset
        >>> from aed_rl.modules import (AEDWorldActionModel, ConvVideoVAE, FASTActionTokenizer,
        ...     HashingInstructionEncoder, HistoryActionAggregator)
        >>> cfg = get_preset("tiny")
        >>> vae = ConvVideoVAE(16, latent_channels=8, width=16, stages=2).freeze()
        >>> tok = FASTActionTokenizer.fit(torch.rand(300, 4) * 2 - 1, vocab_size=64, max_tokens=8)
        >>> model = AEDWorldActionModel.from_config(cfg, action_dim=4, state_dim=5, latent_channels=8,
        ...     latent_tokens=vae.latent_tokens(), vocab_size=tok.vocab_size, text_dim=16)
        >>> policy = AEDPolicy(model, vae=vae, tokenizer=tok,
        ...     aggregator=HistoryActionAggregator([True, True, True, False], cfg.intervals),
        ...     instruction_encoder=HashingInstructionEncoder(embed_dim=16), history=cfg.history,
        ...     execute_steps=cfg.execute_steps, steps=2,
        ...     action_low=-torch.ones(4), action_high=torch.ones(4))
        >>> td = TensorDict({("observation", "image"): torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8),
        ...     ("observation", "state"): torch.randn(2, 5), "language_instruction": ["reach", "push"]}, [2])
        >>> policy(td)["action"].shape
        torch.Size([2, 4])
    """

    def __init__(
        self,
        model: AEDWorldActionModel,
        *,
        vae: ConvVideoVAE,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        aggregator: HistoryActionAggregator | None = None,
        tokenizer: FASTActionTokenizer | PretrainedFASTTokenizer | None = None,
        instruction_encoder: InstructionEncoder | None = None,
        instruction_embedding: torch.Tensor | None = None,
        normalize_state: Callable[[torch.Tensor], torch.Tensor] | None = None,
        history: int = 32,
        execute_steps: int = 10,
        steps: int = 10,
        shift: float = 5.0,
        cached: bool = True,
        request_frames: bool = True,
        image_key: NestedKey = K.IMAGE_KEY,
        state_key: NestedKey = K.STATE_KEY,
        instruction_key: NestedKey = K.INSTRUCTION_KEY,
        action_key: NestedKey = K.ACTION_KEY,
    ) -> None:
        needs_actions = model.action_encoder is not None
        if needs_actions and aggregator is None:
            raise ValueError("AEDPolicy: the model has an action prefix, so an aggregator is required")
        if model.reads_token_ids and tokenizer is None:
            raise ValueError("AEDPolicy: the model retrieves dictionary rows by FAST ids, so a tokenizer is required")
        if history % model.intervals:
            raise ValueError(f"AEDPolicy: history={history} must be divisible by the model's intervals V={model.intervals}")
        if needs_actions:
            _check_aggregation(model, aggregator, tokenizer, history // model.intervals)
        super().__init__(
            FlowMatchingSampler(model, steps=steps, shift=shift, cached=cached), vae=vae, action_low=action_low,
            action_high=action_high, instruction_encoder=instruction_encoder,
            instruction_embedding=instruction_embedding, normalize_state=normalize_state,
            execute_steps=execute_steps, request_frames=request_frames, image_key=image_key, state_key=state_key,
            instruction_key=instruction_key, action_key=action_key,
        )
        self.aggregator, self.tokenizer = aggregator, tokenizer
        self.history = history
        self.interval = history // model.intervals
        self.out_keys = [action_key, K.HISTORY_ACTION_KEY, K.PLAN_STEP_KEY, K.FRAME_REQUEST_KEY]

    @property
    def model(self) -> AEDWorldActionModel:
        return self.planner.model

    @property
    def sampler(self) -> FlowMatchingSampler:
        return self.planner

    def reset(self) -> None:
        """Forget every env's history (the next call starts all episodes afresh)."""
        super().reset()
        self._actions = self._latents = self._encoded = None

    def _frame_lags(self) -> range:
        """A replan reads the frames ``0, k, ..., H_h`` steps back."""
        return range(0, self.history + 1, self.interval)

    def _observe(self, latent: torch.Tensor, encoded: torch.Tensor, start: torch.Tensor, fresh: bool) -> None:
        frames = self.history + 1
        if fresh:
            self._actions = latent.new_zeros(latent.shape[0], self.history, self.action_dim)
            self._latents = latent[:, None].repeat(1, frames, 1, 1)
            self._encoded = encoded[:, None].repeat(1, frames)
        else:
            self._latents = torch.cat([self._latents[:, 1:], latent[:, None]], dim=1)
            self._encoded = torch.cat([self._encoded[:, 1:], encoded[:, None]], dim=1)
        if start.any():
            self._latents[start] = latent[start, None].expand(-1, frames, -1, -1)
            self._encoded[start] = encoded[start, None].expand(-1, frames)
            self._actions[start] = 0.0

    def history_inputs(self, actions: torch.Tensor) -> TensorDictBase:
        """The model's dictionary input from normalised past actions ``actions: (n, H_h, d_f)``.

        What every replanning step computes online, and what the trainer caches per dataset step
        (:mod:`aed_rl.trainers.stages`, stage a): ``HISTORY_ACTION_KEY`` and the aggregator's output,
        plus the FAST ids and mask ``(n, V, M)`` when the policy has a tokenizer.
        """
        inputs = TensorDict({K.HISTORY_ACTION_KEY: actions}, batch_size=actions.shape[:1])
        if self.aggregator is not None:
            self.aggregator(inputs)
            if self.tokenizer is not None:
                ids, mask = self.tokenizer.encode(inputs.get(self.aggregator.out_keys[0]))
                inputs.set(self.model.keys.token_ids, ids.to(actions.device))
                inputs.set(self.model.keys.token_mask, mask.to(actions.device))
        return inputs

    def _inputs(self, td: TensorDictBase, rows: torch.Tensor, batch: int) -> TensorDictBase:
        model = self.model
        self._require_encoded(self._encoded[rows][:, :: self.interval])
        inputs = self.history_inputs(self._actions[rows])
        inputs.update({
            model.keys.history_latent: self._latents[rows][:, :: self.interval],
            model.keys.state: self._state(td, rows, batch).to(self._latents.device),
            model.keys.instruction_embedding: self._instructions(td, batch)[rows].to(self._latents.device),
        })
        return inputs

    def _executed(self, normalised: torch.Tensor, td: TensorDictBase) -> None:
        seen_history = self._actions.clone()
        self._actions = torch.cat([self._actions[:, 1:], normalised[:, None]], dim=1)
        td.set(K.HISTORY_ACTION_KEY, seen_history.reshape(*td.batch_size, self.history, -1).to(td.device or CPU))


def _check_aggregation(model: AEDWorldActionModel, aggregator: HistoryActionAggregator,
                       tokenizer: FASTActionTokenizer | PretrainedFASTTokenizer | None, interval: int) -> None:
    """The aggregator writes what the model (MLP) or the tokenizer (its ``T``) reads (paper App. H.2)."""
    mode = aggregator.mode
    if model.action_encoding == "mlp":
        if mode is AggregationMode.TOK_AGG:
            raise ValueError("AEDPolicy: the MLP encoding reads the aggregated endpoints [n, V, d_f], but the "
                             "aggregator's mode 'tok_agg' writes interval chunks; use 'agg_tok' or 'mlp'")
        return
    steps = interval if mode is AggregationMode.TOK_AGG else 1
    if tokenizer.time_steps != steps:
        raise ValueError(f"AEDPolicy: the aggregator's mode {mode.value!r} gives the tokenizer sequences of "
                         f"{steps} step(s), but it was fitted on T={tokenizer.time_steps} ('tok_agg' needs "
                         f"T = k = {interval}, 'agg_tok' T = 1)")
