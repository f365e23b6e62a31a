"""The diffusion baseline: TorchRL's ``DiffusionActor`` (DDPM, Chi et al., 2023) denoising a whole action chunk.

``DiffusionActor`` hands its score network one vector ``[x_t ; observation ; t]``
(the noisy flat chunk ``H d_f``, the flat observation, the raw DDPM step
``t in {0..T-1}``) and runs the ``T``-step reverse chain at inference;
``DiffusionBCLoss`` trains the score network by noise prediction
(:func:`~aed_rl.objectives.make_diffusion_loss`). The score network here,
:class:`ChunkDenoiser`, is the flow-matching baseline's
:class:`~aed_rl.modules.ActionTransformer` with ``t / T`` as its time, so the
diffusion and flow-matching baselines differ only in their objective and
sampler — a TorchRL-default MLP over ``t`` as a raw number would be a much
weaker denoiser.
"""
from __future__ import annotations

from contextlib import nullcontext

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import DiffusionActor

from aed_rl import keys as K
from aed_rl.modules._checks import check_shape
from aed_rl.modules.flat_observation import FlatObservation
from aed_rl.modules.flow_matching_policy import ActionTransformer
from aed_rl.modules.sampler import deterministic_sampling

__all__ = ["ChunkDenoiser", "make_diffusion_actor", "DiffusionPlanner"]


class ChunkDenoiser(nn.Module):
    """``[*B, H d_f + D_obs + 1]`` (``[x_t ; observation ; t]``) -> predicted noise ``[*B, H d_f]``.

    Args:
        transformer: predicts the noise of ``x_t [B, H, d_f]`` at time ``t / num_steps``.
        observation: the layout of the flat observation (:meth:`FlatObservation.unflatten`).
        num_steps: DDPM steps ``T``.

    Examples:
        >>> import torch
        >>> flat = FlatObservation(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=4)
        >>> net = ChunkDenoiser(ActionTransformer(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6,
        ...     text_dim=4, model_dim=32, layers=1, heads=2, head_dim=16, horizon=8), flat, num_steps=10)
        >>> net(torch.randn(2, 8 * 4 + flat.dim + 1)).shape
        torch.Size([2, 32])
    """

    def __init__(self, transformer: ActionTransformer, observation: FlatObservation, num_steps: int) -> None:
        super().__init__()
        self.transformer, self.observation, self.num_steps = transformer, observation, num_steps
        self.chunk_shape = (transformer.horizon, transformer.action_dim)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        chunk = self.chunk_shape[0] * self.chunk_shape[1]
        check_shape("score network input", inputs, (*("*",) * (inputs.ndim - 1), chunk + self.observation.dim + 1))
        flat = inputs.reshape(-1, inputs.shape[-1])
        noisy, observation, t = flat[:, :chunk], flat[:, chunk:-1], flat[:, -1]
        noise = self.transformer(noisy.unflatten(-1, self.chunk_shape), t / self.num_steps,
                                 *self.observation.unflatten(observation))
        return noise.flatten(1).reshape(*inputs.shape[:-1], chunk)


def make_diffusion_actor(*, observation: FlatObservation, num_steps: int = 100,
                         action_key: NestedKey = K.FLAT_ACTION_CHUNK_KEY, **sizes) -> DiffusionActor:
    """``DiffusionActor`` over flat chunks ``[B, H d_f]`` with a :class:`ChunkDenoiser` of :class:`ActionTransformer`
    ``sizes``; reads ``observation.out_keys[0]``, writes ``action_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> flat = FlatObservation(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=4)
        >>> actor = make_diffusion_actor(observation=flat, num_steps=5, action_dim=4, state_dim=5,
        ...     latent_channels=8, latent_tokens=6, text_dim=4, model_dim=32, layers=1, heads=2, head_dim=16, horizon=8)
        >>> actor(TensorDict({("baseline", "observation"): torch.randn(3, flat.dim)}, [3]))["baseline", "action_chunk"].shape
        torch.Size([3, 32])
    """
    transformer = ActionTransformer(**sizes)
    return DiffusionActor(action_dim=transformer.horizon * transformer.action_dim,
                          score_network=ChunkDenoiser(transformer, observation, num_steps), num_steps=num_steps,
                          in_keys=list(observation.out_keys), out_keys=[action_key])


class DiffusionPlanner(TensorDictModuleBase):
    """A :class:`~aed_rl.modules.ChunkPlanner`: the actor's DDPM reverse chain, unflattened to ``[B, H, d_f]``.

    Args:
        actor: :func:`make_diffusion_actor`'s module (trained). observation: builds its input vector.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys as K
        >>> flat = FlatObservation(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=4)
        >>> planner = DiffusionPlanner(make_diffusion_actor(observation=flat, num_steps=5, action_dim=4, state_dim=5,
        ...     latent_channels=8, latent_tokens=6, text_dim=4, model_dim=32, layers=1, heads=2, head_dim=16,
        ...     horizon=8), flat)
        >>> td = TensorDict({K.CURRENT_LATENT_KEY: torch.randn(2, 6, 8), K.STATE_KEY: torch.randn(2, 5),
        ...     K.INSTRUCTION_EMBEDDING_KEY: torch.randn(2, 3, 4)}, batch_size=[2])
        >>> planner.sample(td).shape
        torch.Size([2, 8, 4])
    """

    def __init__(self, actor: DiffusionActor, observation: FlatObservation, *,
                 out_key: NestedKey = K.ACTION_CHUNK_KEY) -> None:
        super().__init__()
        self.actor, self.observation = actor, observation
        self.horizon, self.action_dim = actor.module.score_network.chunk_shape
        self.in_keys, self.out_keys = list(observation.in_keys), [out_key]

    @torch.no_grad()
    def sample(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The chunk ``[B, H, d_f]``: a DDPM chain from noise, or from zeros without noise injections under a
        deterministic exploration type (``DETERMINISTIC`` for TorchRL's actor; ``MODE``/``MEAN`` too here)."""
        deterministic = set_exploration_type(ExplorationType.DETERMINISTIC) if deterministic_sampling() else nullcontext()
        with deterministic:
            out = self.actor(self.observation(tensordict.copy()))
        return out.get(self.actor.out_keys[0]).unflatten(-1, (self.horizon, self.action_dim))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.sample(tensordict))
        return tensordict
