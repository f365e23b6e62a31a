"""``AEDPolicy``: the AED world action model as a receding-horizon TorchRL policy (paper Sec. 3.4, App. C.4)."""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from aed_rl import keys as K
from aed_rl.modules.aggregation import HistoryActionAggregator
from aed_rl.modules.fast_tokenizer import FASTActionTokenizer
from aed_rl.modules.instruction import InstructionEncoder
from aed_rl.modules.sampler import FlowMatchingSampler
from aed_rl.modules.video_vae import ConvVideoVAE
from aed_rl.modules.world_action_model import AEDWorldActionModel

__all__ = ["AEDPolicy"]


class AEDPolicy(TensorDictModuleBase):
    """Predict an ``H``-step chunk, execute the first ``n``, replan; one history per env.

    Per env it keeps the last ``H_h`` executed (normalised) actions and the
    video latents of the last ``V k + 1`` frames, of which every ``k``-th
    feeds the model. At an episode start (``is_init`` or ``done`` True, or the
    first call) the history is the current frame repeated and zero actions,
    and a new chunk is planned. Replanning runs only for the envs that need it.

    Reads ``image_key`` (``uint8 [*B, 3, S, W]``), ``state_key`` (``[*B, d_s]``)
    and the instruction (``instruction_key``, text) unless
    ``INSTRUCTION_EMBEDDING_KEY`` is present; ``is_init``/``done`` if present
    (add TorchRL's ``InitTracker`` to the env). Writes ``action_key``
    (``[*B, d_f]`` in env units: the min-max normalisation ``[-1, 1]`` is
    undone with ``action_low``/``action_high``), ``HISTORY_ACTION_KEY``
    (the normalised history the step saw) and ``PLAN_STEP_KEY``.

    Args:
        model: the trained world action model (eval mode is set).

    Keyword Args:
        vae: the frozen video VAE (frames -> latents).
        aggregator: history aggregation (paper Eq. 1; ``None`` if the model has no action prefix).
        tokenizer: the fitted FAST tokenizer (``None`` for the MLP encoding or no prefix).
        instruction_encoder: text -> ``[n, T_c, d_c]``; or pass ``instruction_embedding``
            ``[T_c, d_c]`` used for every env.
        action_low, action_high: ``[d_f]`` bounds of the min-max normalisation.
        normalize_state: maps raw env state to the model's normalised state.
        history: ``H_h``. execute_steps: ``n``. steps: Euler steps ``K``.
        shift: ``tau`` shift. cached: use the K/V cache.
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
        tokenizer: FASTActionTokenizer | None = None,
        instruction_encoder: InstructionEncoder | None = None,
        instruction_embedding: torch.Tensor | None = None,
        normalize_state: Callable[[torch.Tensor], torch.Tensor] | None = None,
        history: int = 32,
        execute_steps: int = 10,
        steps: int = 10,
        shift: float = 5.0,
        cached: bool = True,
        image_key: NestedKey = K.IMAGE_KEY,
        state_key: NestedKey = K.STATE_KEY,
        instruction_key: NestedKey = K.INSTRUCTION_KEY,
        action_key: NestedKey = K.ACTION_KEY,
    ) -> None:
        super().__init__()
        needs_actions = model.action_encoder is not None
        if needs_actions and aggregator is None:
            raise ValueError("AEDPolicy: the model has an action prefix, so an aggregator is required")
        if needs_actions and model.action_encoding == "tokens" and tokenizer is None:
            raise ValueError("AEDPolicy: the model retrieves dictionary rows by FAST ids, so a tokenizer is required")
        if instruction_encoder is None and instruction_embedding is None:
            raise ValueError("AEDPolicy: pass instruction_encoder or instruction_embedding [T_c, d_c]")
        if history % model.intervals:
            raise ValueError(f"AEDPolicy: history={history} must be divisible by the model's intervals V={model.intervals}")
        if not 1 <= execute_steps <= model.horizon:
            raise ValueError(f"AEDPolicy: execute_steps={execute_steps} must lie in [1, horizon={model.horizon}]")
        low, high = torch.as_tensor(action_low).float(), torch.as_tensor(action_high).float()
        if low.shape != (model.action_dim,) or high.shape != (model.action_dim,):
            raise ValueError(f"AEDPolicy: action_low/action_high: expected shape [{model.action_dim}], "
                             f"got {list(low.shape)} and {list(high.shape)}")
        self.model = model.eval()
        self.vae = vae.freeze()
        self.sampler = FlowMatchingSampler(model, steps=steps, shift=shift, cached=cached)
        self.aggregator, self.tokenizer = aggregator, tokenizer
        self.instruction_encoder = instruction_encoder
        self.instruction_embedding = instruction_embedding
        self.normalize_state = normalize_state
        self.history, self.execute_steps = history, execute_steps
        self.interval = history // model.intervals
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.image_key, self.state_key, self.instruction_key, self.action_key = image_key, state_key, instruction_key, action_key
        self.in_keys = [image_key, state_key, instruction_key, "is_init", "done"]
        self.out_keys = [action_key, K.HISTORY_ACTION_KEY, K.PLAN_STEP_KEY]
        self.reset()

    def reset(self) -> None:
        """Forget every env's history (the next call starts all episodes afresh)."""
        self._actions = self._latents = self._plan = self._cursor = None

    # -- helpers ------------------------------------------------------------------------------
    def _instructions(self, td: TensorDictBase, batch: int) -> torch.Tensor:
        if K.INSTRUCTION_EMBEDDING_KEY in td.keys(include_nested=True):
            return td.get(K.INSTRUCTION_EMBEDDING_KEY).reshape(batch, *td.get(K.INSTRUCTION_EMBEDDING_KEY).shape[-2:])
        if self.instruction_encoder is None:
            return self.instruction_embedding.expand(batch, -1, -1)
        text = td.get(self.instruction_key, None)
        if text is None:
            raise ValueError(f"AEDPolicy: missing instruction key {self.instruction_key!r} (text per env)")
        text = text.tolist() if hasattr(text, "tolist") else text
        texts = [text] * batch if isinstance(text, str) else [str(t) for t in _flatten(text)]
        if len(texts) != batch:
            raise ValueError(f"AEDPolicy: {self.instruction_key!r}: expected {batch} instructions, got {len(texts)}")
        return self.instruction_encoder(texts)

    def _episode_start(self, td: TensorDictBase, batch: int) -> torch.Tensor:
        start = torch.zeros(batch, dtype=torch.bool)
        for key in ("is_init", "done"):
            flag = td.get(key, None)
            if flag is not None:
                start |= flag.reshape(batch, -1).any(-1).cpu()
        if self._actions is None or self._actions.shape[0] != batch:
            start[:] = True
        return start

    def _plan_chunks(self, td: TensorDictBase, rows: torch.Tensor, batch: int) -> torch.Tensor:
        """Sample chunks ``[len(rows), H, d_f]`` for the envs ``rows``."""
        model = self.model
        state = td.get(self.state_key).reshape(batch, -1)[rows].float()
        if self.normalize_state is not None:
            state = self.normalize_state(state)
        inputs = TensorDict(
            {
                model.keys.history_latent: self._latents[rows][:, :: self.interval],
                model.keys.state: state.to(self._latents.device),
                model.keys.instruction_embedding: self._instructions(td, batch)[rows].to(self._latents.device),
                K.HISTORY_ACTION_KEY: self._actions[rows],
            },
            batch_size=[len(rows)],
        )
        if self.aggregator is not None:
            self.aggregator(inputs)
            if self.tokenizer is not None:
                ids, mask = self.tokenizer.encode(inputs.get(self.aggregator.out_keys[0]))
                inputs.set(model.keys.token_ids, ids.to(self._latents.device))
                inputs.set(model.keys.token_mask, mask.to(self._latents.device))
        return self.sampler.sample(inputs).clamp(-1.0, 1.0)

    # -- the step -------------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        image = tensordict.get(self.image_key, None)
        if image is None:
            raise ValueError(f"AEDPolicy: missing image key {self.image_key!r} (uint8 [*B, 3, S, W])")
        batch = max(tensordict.batch_size.numel(), 1)
        latent = self.vae.encode(image.reshape(batch, *image.shape[-3:]).to(self.action_low.device))
        start = self._episode_start(tensordict, batch)
        frames = self.history + 1
        if self._actions is None or self._actions.shape[0] != batch:
            d_f, horizon = self.model.action_dim, self.model.horizon
            self._actions = latent.new_zeros(batch, self.history, d_f)
            self._latents = latent[:, None].repeat(1, frames, 1, 1)
            self._plan = latent.new_zeros(batch, horizon, d_f)
            self._cursor = torch.zeros(batch, dtype=torch.long)
        else:
            self._latents = torch.cat([self._latents[:, 1:], latent[:, None]], dim=1)
        if start.any():
            self._latents[start] = latent[start, None].expand(-1, frames, -1, -1)
            self._actions[start] = 0.0
            self._cursor[start] = self.execute_steps
        replan = self._cursor >= self.execute_steps
        if replan.any():
            rows = replan.nonzero().squeeze(-1)
            self._plan[rows] = self._plan_chunks(tensordict, rows, batch)
            self._cursor[rows] = 0
        seen_history = self._actions.clone()
        normalised = self._plan[torch.arange(batch), self._cursor]
        self._cursor += 1
        self._actions = torch.cat([self._actions[:, 1:], normalised[:, None]], dim=1)
        action = self.action_low + (normalised + 1) / 2 * (self.action_high - self.action_low)
        shape = tensordict.batch_size
        tensordict.set(self.action_key, action.reshape(*shape, -1))
        tensordict.set(K.HISTORY_ACTION_KEY, seen_history.reshape(*shape, self.history, -1))
        tensordict.set(K.PLAN_STEP_KEY, (self._cursor - 1).reshape(shape))
        return tensordict


def _flatten(items: Sequence) -> list:
    out = []
    for item in items:
        out.extend(_flatten(item) if isinstance(item, (list, tuple)) else [item])
    return out
