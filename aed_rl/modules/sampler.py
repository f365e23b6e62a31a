"""Flow-matching sampler: K Euler steps from tau=1 (noise) to tau=0 (data)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, exploration_type

from aed_rl.flow_schedule import shift_tau, tau_grid
from aed_rl.keys import ACTION_CHUNK_KEY
from aed_rl.modules._checks import check_positive_int
from aed_rl.modules.world_action_model import AEDWorldActionModel

__all__ = ["FlowMatchingSampler", "deterministic_sampling", "shift_tau", "tau_grid"]

#: TorchRL exploration types that ask for a repeatable action, not a sample.
DETERMINISTIC_TYPES = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)


def deterministic_sampling() -> bool:
    """Whether TorchRL's current exploration type (``set_exploration_type``) is one of ``DETERMINISTIC_TYPES``.

    The samplers then start from zero noise instead of ``N(0, I)`` (as TorchRL's ``DiffusionActor`` does under
    ``DETERMINISTIC``); unset (the default) or ``RANDOM`` samples.
    """
    return exploration_type() in DETERMINISTIC_TYPES


class FlowMatchingSampler(TensorDictModuleBase):
    """Sample an action chunk with K Euler steps of ``dx/dtau = v(x, tau)``.

    ``x_{i+1} = x_i + (tau_{i+1} - tau_i) v(x_i, tau_i)``, ``x_0 ~ N(0, I)``
    (``x_0 = 0`` under a deterministic exploration type, :func:`deterministic_sampling`),
    ``tau`` on the shifted grid of :func:`tau_grid`. Video is never denoised:
    with ``cached=True`` the video expert runs once on the clean current
    frame and the K steps reuse its per-layer keys/values and the prefix's
    (:meth:`AEDWorldActionModel.prefill`); ``cached=False`` recomputes
    everything each step (the reference; same result to float tolerance).

    Args:
        model: the world action model; with ``cached=False``, any module with
            ``action_velocity(td, x, tau)``, ``horizon``, ``action_dim``, ``param_dtype`` and
            ``condition_keys`` (e.g. :class:`~aed_rl.modules.FlowMatchingActionModel`). The chunk has the
            model's ``param_dtype``; the flow times stay in float32 (float64 for a float64 model).

    Keyword Args:
        steps: ``K``. shift: ``s``. cached: use the K/V cache (needs the model's ``prefill``).
        out_key: where the chunk ``[B, H, d_f]`` (normalised actions) goes.
        compile: opt-in, with ``cached=True``: run the Euler steps after the first through
            ``torch.compile`` (compiled on the first chunk, tens of seconds on a CPU, and again for a new
            batch size; same result to float tolerance). At batch 1 on a CPU eager PyTorch spends most
            of a step dispatching ~100 small ops, which the compiled step fuses.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys as K
        >>> from aed_rl.config import get_preset
        >>> model = AEDWorldActionModel.from_config(get_preset("tiny"), action_dim=4, state_dim=5,
        ...     latent_channels=8, latent_tokens=6, vocab_size=64, text_dim=12)
        >>> td = TensorDict({K.HISTORY_LATENT_KEY: torch.randn(2, 5, 6, 8), K.STATE_KEY: torch.randn(2, 5),
        ...     K.INSTRUCTION_EMBEDDING_KEY: torch.randn(2, 3, 12),
        ...     K.TOKEN_IDS_KEY: torch.randint(0, 64, (2, 4, 8)),
        ...     K.TOKEN_MASK_KEY: torch.ones(2, 4, 8, dtype=torch.bool)}, batch_size=[2])
        >>> FlowMatchingSampler(model, steps=4)(td)[K.ACTION_CHUNK_KEY].shape
        torch.Size([2, 8, 4])
    """

    def __init__(self, model: AEDWorldActionModel, *, steps: int = 10, shift: float = 5.0, cached: bool = True,
                 out_key: NestedKey = ACTION_CHUNK_KEY, compile: bool = False) -> None:
        if cached and not hasattr(model, "prefill"):
            raise ValueError(f"FlowMatchingSampler: {type(model).__name__} has no K/V cache (prefill); "
                             "pass cached=False")
        super().__init__()
        self.model = model
        self.steps, self.shift, self.cached = steps, shift, cached
        step = model.cached_action_velocity if cached else None
        self._step = torch.compile(step, dynamic=False) if compile and cached else step
        self.register_buffer("taus", tau_grid(steps, shift), persistent=False)
        self.in_keys = list(model.condition_keys)
        self.out_keys = [out_key]

    @property
    def horizon(self) -> int:
        return self.model.horizon

    @property
    def action_dim(self) -> int:
        return self.model.action_dim

    @torch.inference_mode()  # cheaper per op than no_grad: no version counters
    def sample(self, tensordict: TensorDictBase, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The chunk ``[B, H, d_f]``; ``noise`` (same shape) fixes the starting point ``x at tau=1``
        (default: ``N(0, I)``, zeros under a deterministic exploration type), of the model's ``param_dtype``."""
        batch = tensordict.batch_size[0] if tensordict.batch_dims else 1
        return self._integrate(tensordict, self._noise(noise, (batch, self.horizon, self.action_dim)))

    @torch.inference_mode()
    def sample_many(self, tensordict: TensorDictBase, n: int, noise: torch.Tensor | None = None) -> torch.Tensor:
        """``n`` chunks per observation, ``[B, n, H, d_f]``, in one batched call: the video expert and the prefix
        run once per observation (the cache is repeated ``n`` times), the K Euler steps on ``B n`` chunks.
        ``noise`` ``[B, n, H, d_f]``: their starting points (default ``N(0, I)``; zeros under a deterministic
        exploration type, which makes the ``n`` chunks equal). Chunk ``(b, j)`` is what :meth:`sample` gives
        observation ``b`` from ``noise[b, j]``, to float tolerance."""
        check_positive_int("FlowMatchingSampler.sample_many", "n", n)
        batch = tensordict.batch_size[0] if tensordict.batch_dims else 1
        shape = (batch, n, self.horizon, self.action_dim)
        x = self._noise(noise, shape).flatten(0, 1)
        return self._integrate(tensordict, x, repeats=n).unflatten(0, (batch, n))

    def _noise(self, noise: torch.Tensor | None, shape: tuple[int, ...]) -> torch.Tensor:
        dtype = self.model.param_dtype
        if noise is None:
            draw = torch.zeros if deterministic_sampling() else torch.randn
            return draw(shape, device=self.taus.device, dtype=dtype)
        if tuple(noise.shape) != shape or noise.dtype != dtype:
            raise ValueError(f"noise: expected shape {list(shape)} and dtype {dtype}, got {list(noise.shape)} "
                             f"and {noise.dtype}")
        return noise

    def _integrate(self, tensordict: TensorDictBase, x: torch.Tensor, repeats: int = 1) -> torch.Tensor:
        """The K Euler steps from ``x [B repeats, H, d_f]`` at ``tau = 1``; observation ``b`` conditions rows
        ``b repeats .. (b + 1) repeats - 1``."""
        model = self.model
        taus = self.taus.to(torch.promote_types(model.param_dtype, torch.float32))
        batch = x.shape[0]
        if self.cached:
            cache = model.prefill(tensordict)
            cache = cache.repeat_interleave(repeats) if repeats > 1 else cache
            emb, mod = model.mot.action_time(taus[:-1])  # everything that depends only on tau, for the whole grid
            grid = [m.unbind(0) for m in model.mot.step_modulations(mod)]  # per layer, K x [6, d_a]
        elif repeats > 1:
            tensordict = tensordict.repeat_interleave(repeats, dim=0)
        dts = (taus[1:] - taus[:-1]).unbind(0)
        for i in range(self.steps):
            tau = taus[i].expand(batch)
            if self.cached:
                time = (emb[i].expand(batch, -1), mod[i].expand(batch, -1, -1))
                # the first step also caches the prefix (eager: it runs once per chunk)
                step = self._step if cache.pending_prefix is None else model.cached_action_velocity
                v = step(cache, x, tau, time=time, layer_mods=[g[i] for g in grid])
            else:
                v = model.action_velocity(tensordict, x, tau)
            x = x + dts[i] * v
        return x

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.sample(tensordict))
        return tensordict
