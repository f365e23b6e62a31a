"""``ChunkPolicy``: any action-chunk planner as a receding-horizon TorchRL policy (plan ``H``, execute ``n``, replan)."""
from __future__ import annotations

from typing import Callable, Protocol, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from aed_rl import keys as K
from aed_rl.devices import CPU
from aed_rl.modules.instruction import InstructionEncoder
from aed_rl.modules.video_vae import ConvVideoVAE

__all__ = ["ChunkPolicy", "ChunkPlanner"]


class ChunkPlanner(Protocol):
    """What :class:`ChunkPolicy` asks for a chunk: ``sample(td) -> [n, H, d_f]`` normalised actions."""

    horizon: int
    action_dim: int

    def sample(self, tensordict: TensorDictBase) -> torch.Tensor: ...


class ChunkPolicy(TensorDictModuleBase):
    """Predict an ``H``-step chunk, execute the first ``n``, replan; one plan per env.

    The frozen VAE encodes the current frames that the policy will read. At an
    episode start (``is_init`` or ``done`` True, the first call, or a new batch size)
    and after ``n`` executed actions, the envs that need it get a new chunk from
    ``planner.sample`` on a tensordict of ``CURRENT_LATENT_KEY`` ``[n, R, c_z]``,
    ``STATE_KEY`` ``[n, d_s]`` (after ``normalize_state``) and
    ``INSTRUCTION_EMBEDDING_KEY`` ``[n, T_c, d_c]`` — the inputs of the
    baselines (:class:`~aed_rl.modules.FlowMatchingActionModel`, TorchRL's
    ACT and diffusion policies). :class:`~aed_rl.modules.AEDPolicy` is this
    loop with a history of actions and frames.

    Reads ``image_key`` (``uint8 [*B, 3, S, W]``), ``state_key`` (``[*B, d_s]``)
    and the instruction (``instruction_key``, text) unless
    ``INSTRUCTION_EMBEDDING_KEY`` is present, and ``is_init`` (add TorchRL's
    ``InitTracker`` to the env; ``done`` is read too). Writes ``action_key``
    (``[*B, d_f]`` in env units: the min-max normalisation ``[-1, 1]`` is
    undone with ``action_low``/``action_high``) and ``PLAN_STEP_KEY``.

    Frames on request: the policy knows which steps' frames it will read (here the replanning steps,
    ``t = 0, n, 2n, ...`` from the episode start; :class:`~aed_rl.modules.AEDPolicy` also the frames of
    its history; :meth:`reads_frame`) and encodes only at the steps where some env reads one (then
    every rendered frame of the step, in one call). After each step it writes ``FRAME_REQUEST_KEY``
    (``bool [*B]``) next to the action: whether it will read the next step's frame. The project's envs
    (:mod:`aed_rl.collectors.frame_requests`) render only the requested frames (a reset always renders)
    and mark the others ``FRAME_RENDERED_KEY`` False; a frame the policy reads with that flag False
    raises ``ValueError``. An env that ignores the request and writes no flag gets the same actions.
    ``request_frames=False`` writes no request (every frame rendered, e.g. for videos).
    ``examples/frames_on_request.py`` runs it in ``TransformedEnv(env, InitTracker())`` and ``SerialEnv``.

    Without ``is_init`` the policy cannot see an auto-reset (TorchRL's
    collectors, ``env.rollout(..., break_when_any_done=False)``) and would
    carry the old episode's chunk into the new one, so only a call that
    starts every episode (the first, after :meth:`reset`, or a new batch
    size) may omit it; any other raises ``ValueError``.

    Sampling follows TorchRL's exploration type: under ``DETERMINISTIC``,
    ``MODE`` or ``MEAN`` (``set_exploration_type``) the flow-matching and
    diffusion planners start from zero noise, so the same inputs give the
    same chunk (:func:`~aed_rl.modules.sampler.deterministic_sampling`).

    Args:
        planner: a :class:`ChunkPlanner` (eval mode is set when it is an ``nn.Module``).

    Keyword Args:
        vae: the frozen video VAE (frames -> latents).
        action_low, action_high: ``[d_f]`` bounds of the min-max normalisation.
        instruction_encoder: text -> ``[n, T_c, d_c]``; or pass ``instruction_embedding``
            ``[T_c, d_c]`` used for every env.
        normalize_state: maps raw env state to the planner's normalised state.
        execute_steps: ``n``.
        request_frames: write ``FRAME_REQUEST_KEY`` (default True).
        image_key, state_key, instruction_key, action_key: env keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl.modules import (ConvVideoVAE, FlowMatchingActionModel, FlowMatchingSampler,
        ...     HashingInstructionEncoder)
        >>> vae = ConvVideoVAE(16, latent_channels=8, width=16, stages=2).freeze()
        >>> model = FlowMatchingActionModel(action_dim=4, state_dim=5, latent_channels=8,
        ...     latent_tokens=vae.latent_tokens(), text_dim=16, model_dim=32, layers=1, heads=2, head_dim=16, horizon=8)
        >>> policy = ChunkPolicy(FlowMatchingSampler(model, steps=2, cached=False), vae=vae,
        ...     instruction_encoder=HashingInstructionEncoder(embed_dim=16), execute_steps=4,
        ...     action_low=-torch.ones(4), action_high=torch.ones(4))
        >>> td = TensorDict({("observation", "image"): torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8),
        ...     ("observation", "state"): torch.randn(2, 5), "language_instruction": ["reach", "push"]}, [2])
        >>> out = policy(td)
        >>> out["action"].shape, out["aed", "plan_step"].tolist(), out["aed", "frame_request"].tolist()
        (torch.Size([2, 4]), [0, 0], [False, False])
    """

    def __init__(
        self,
        planner: ChunkPlanner,
        *,
        vae: ConvVideoVAE,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        instruction_encoder: InstructionEncoder | None = None,
        instruction_embedding: torch.Tensor | None = None,
        normalize_state: Callable[[torch.Tensor], torch.Tensor] | None = None,
        execute_steps: int = 10,
        request_frames: bool = True,
        image_key: NestedKey = K.IMAGE_KEY,
        state_key: NestedKey = K.STATE_KEY,
        instruction_key: NestedKey = K.INSTRUCTION_KEY,
        action_key: NestedKey = K.ACTION_KEY,
    ) -> None:
        super().__init__()
        name = type(self).__name__
        if instruction_encoder is None and instruction_embedding is None:
            raise ValueError(f"{name}: pass instruction_encoder or instruction_embedding [T_c, d_c]")
        horizon, action_dim = planner.horizon, planner.action_dim
        if not 1 <= execute_steps <= horizon:
            raise ValueError(f"{name}: execute_steps={execute_steps} must lie in [1, horizon={horizon}]")
        low, high = torch.as_tensor(action_low).float(), torch.as_tensor(action_high).float()
        if low.shape != (action_dim,) or high.shape != (action_dim,):
            raise ValueError(f"{name}: action_low/action_high: expected shape [{action_dim}], "
                             f"got {list(low.shape)} and {list(high.shape)}")
        self.planner = planner.eval() if isinstance(planner, nn.Module) else planner
        self.vae = vae.freeze()
        self.instruction_encoder = instruction_encoder
        self.instruction_embedding = instruction_embedding
        self.normalize_state = normalize_state
        self.horizon, self.action_dim, self.execute_steps = horizon, action_dim, execute_steps
        self.request_frames = request_frames
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.image_key, self.state_key, self.instruction_key, self.action_key = image_key, state_key, instruction_key, action_key
        #: ``(tensordict, rows [n], chunk [n, H, d_f]) -> chunk [n, H, d_f]``: what to execute instead of a
        #: new chunk (normalised; ``None``: the planner's own). Set by :class:`~aed_rl.collectors.ExpertGate`.
        self.chunk_gate: Callable[[TensorDictBase, torch.Tensor, torch.Tensor], torch.Tensor] | None = None
        self.in_keys = [image_key, state_key, instruction_key, "is_init", "done", K.FRAME_RENDERED_KEY]
        self.out_keys = [action_key, K.PLAN_STEP_KEY, K.FRAME_REQUEST_KEY]
        self.reset()

    def reset(self) -> None:
        """Forget every env's plan (the next call starts all episodes afresh)."""
        self._latent = self._plan = self._cursor = self._t = None

    # -- what a subclass with more memory (AEDPolicy) overrides ---------------------------------------
    def _frame_lags(self) -> range:
        """How many steps before a replan the frames it reads lie: the current one only."""
        return range(1)

    def _observe(self, latent: torch.Tensor, encoded: torch.Tensor, start: torch.Tensor, fresh: bool) -> None:
        """Take in the current frames' latents ``[B, R, c_z]`` (``encoded``: the envs whose frame was
        encoded, the others' rows are zeros; ``start``: envs starting an episode; ``fresh``: all envs are new)."""
        self._latent, self._latent_encoded = latent, encoded

    def _inputs(self, td: TensorDictBase, rows: torch.Tensor, batch: int) -> TensorDictBase:
        """The planner's inputs for the envs ``rows``."""
        self._require_encoded(self._latent_encoded[rows])
        device = self._latent.device
        return TensorDict(
            {
                K.CURRENT_LATENT_KEY: self._latent[rows],
                K.STATE_KEY: self._state(td, rows, batch).to(device),
                K.INSTRUCTION_EMBEDDING_KEY: self._instructions(td, batch)[rows].to(device),
            },
            batch_size=[len(rows)],
        )

    def _executed(self, normalised: torch.Tensor, td: TensorDictBase) -> None:
        """Called with this step's normalised actions ``[B, d_f]`` before they are written."""

    # -- helpers ------------------------------------------------------------------------------
    def env_actions(self, normalised: torch.Tensor) -> torch.Tensor:
        """``[..., d_f]``: actions in the policy's ``[-1, 1]`` as the env takes them (the data's min–max
        scaling between ``action_low`` and ``action_high`` undone), on ``normalised``'s device."""
        low, high = self.action_low.to(normalised.device), self.action_high.to(normalised.device)
        return low + (normalised + 1) / 2 * (high - low)

    def normalised_actions(self, action: torch.Tensor) -> torch.Tensor:
        """``[..., d_f]``: the inverse of :meth:`env_actions`."""
        low, high = self.action_low.to(action.device), self.action_high.to(action.device)
        return (action - low) / (high - low) * 2 - 1

    def reads_frame(self, t: torch.Tensor) -> torch.Tensor:
        """``bool``: whether the policy will read the frame of episode step ``t`` (``long``, any shape).

        Replans happen at ``t = 0, n, 2n, ...``; a replan at ``r`` reads the frames ``r - lag`` for each
        of :meth:`_frame_lags` (frames before the episode start are its first frame, always read).
        """
        return torch.stack([(t + lag) % self.execute_steps == 0 for lag in self._frame_lags()]).any(0)

    def _encode(self, td: TensorDictBase, read: torch.Tensor, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Latents ``[B, R, c_z]`` of the step's frames and which rows hold one (``bool [B]``).

        A step where no env reads its frame (``read``, ``bool [B]``) encodes nothing; otherwise every
        rendered frame is encoded in one call (an env that renders every frame gets its batch encoded as
        before, bit for bit: convolutions may round differently for another batch size) and the other
        rows are zeros. Raises ``ValueError`` where a frame to read is marked unrendered
        (``FRAME_RENDERED_KEY`` False).
        """
        name = type(self).__name__
        image = td.get(self.image_key, None)
        if image is None:
            raise ValueError(f"{name}: missing image key {self.image_key!r} (uint8 [*B, 3, S, W])")
        image = image.reshape(batch, *image.shape[-3:])
        rendered = td.get(K.FRAME_RENDERED_KEY, None)
        rendered = torch.ones(batch, dtype=torch.bool) if rendered is None else rendered.reshape(batch).cpu()
        missing = read & ~rendered
        if missing.any():
            raise ValueError(
                f"{name}: env(s) {missing.nonzero().flatten().tolist()} did not render the frame the policy "
                f"reads at this step ({K.FRAME_RENDERED_KEY!r} False): the previous step's "
                f"{K.FRAME_REQUEST_KEY!r} was lost or overwritten, or another policy drove the episode"
            )
        device = self.action_low.device
        encoded = rendered & read.any()
        if encoded.all():
            return self.vae.encode(image.to(device)), encoded
        latent = torch.zeros(batch, self.vae.latent_tokens(image.shape[-1]), self.vae.latent_channels, device=device)
        if encoded.any():
            latent[encoded.to(device)] = self.vae.encode(image[encoded].to(device))
        return latent, encoded

    def _require_encoded(self, encoded: torch.Tensor) -> None:
        """Guard: a latent the policy did not encode (its frame was not to be read) never reaches the model."""
        if not encoded.all():
            raise RuntimeError(f"{type(self).__name__}: a replan reads a frame the policy did not encode "
                               "(reads_frame is out of step with the replanning schedule)")

    def _state(self, td: TensorDictBase, rows: torch.Tensor, batch: int) -> torch.Tensor:
        state = td.get(self.state_key).reshape(batch, -1)[rows].float()
        return self.normalize_state(state) if self.normalize_state is not None else state

    def _instructions(self, td: TensorDictBase, batch: int) -> torch.Tensor:
        if K.INSTRUCTION_EMBEDDING_KEY in td.keys(include_nested=True):
            return td.get(K.INSTRUCTION_EMBEDDING_KEY).reshape(batch, *td.get(K.INSTRUCTION_EMBEDDING_KEY).shape[-2:])
        if self.instruction_encoder is None:
            return self.instruction_embedding.expand(batch, -1, -1)
        name = type(self).__name__
        text = td.get(self.instruction_key, None)
        if text is None:
            raise ValueError(f"{name}: missing instruction key {self.instruction_key!r} (text per env)")
        text = text.tolist() if hasattr(text, "tolist") else text
        texts = [text] * batch if isinstance(text, str) else [str(t) for t in _flatten(text)]
        if len(texts) != batch:
            raise ValueError(f"{name}: {self.instruction_key!r}: expected {batch} instructions, got {len(texts)}")
        return self.instruction_encoder(texts)

    def _episode_start(self, td: TensorDictBase, batch: int, fresh: bool) -> torch.Tensor:
        """``bool [B]``: the envs starting an episode (all of them when ``fresh``)."""
        if not fresh and "is_init" not in td.keys():
            raise ValueError(
                f"{type(self).__name__}: missing 'is_init' after the first step: an auto-reset episode would "
                "continue the old one's chunk and history; add TorchRL's InitTracker to the env "
                "(TransformedEnv(env, InitTracker())) or call reset() before each episode"
            )
        start = torch.full((batch,), fresh, dtype=torch.bool)
        for key in ("is_init", "done"):
            flag = td.get(key, None)
            if flag is not None:
                start |= flag.reshape(batch, -1).any(-1).cpu()
        return start

    # -- the step -------------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = max(tensordict.batch_size.numel(), 1)
        fresh = self._plan is None or self._plan.shape[0] != batch
        start = self._episode_start(tensordict, batch, fresh)
        if fresh:
            self._plan = self.action_low.new_zeros(batch, self.horizon, self.action_dim)
            self._cursor = torch.zeros(batch, dtype=torch.long)
            self._t = torch.zeros(batch, dtype=torch.long)
        self._t[start] = 0
        latent, encoded = self._encode(tensordict, self.reads_frame(self._t), batch)
        self._observe(latent, encoded, start, fresh)
        self._cursor[start] = self.execute_steps
        replan = self._cursor >= self.execute_steps
        if replan.any():
            rows = replan.nonzero().squeeze(-1)
            plan = self.planner.sample(self._inputs(tensordict, rows, batch)).clamp(-1.0, 1.0)
            self._plan[rows] = plan if self.chunk_gate is None else self.chunk_gate(tensordict, rows, plan)
            self._cursor[rows] = 0
        normalised = self._plan[torch.arange(batch), self._cursor]
        self._cursor += 1
        self._t += 1
        self._executed(normalised, tensordict)
        action = self.env_actions(normalised)
        shape = tensordict.batch_size
        tensordict.set(self.action_key, action.reshape(*shape, -1).to(tensordict.device or CPU))
        tensordict.set(K.PLAN_STEP_KEY, (self._cursor - 1).reshape(shape))
        if self.request_frames:
            tensordict.set(K.FRAME_REQUEST_KEY, self.reads_frame(self._t).reshape(shape))
        return tensordict


def _flatten(items: Sequence) -> list:
    out = []
    for item in items:
        out.extend(_flatten(item) if isinstance(item, (list, tuple)) else [item])
    return out
