"""Acting in the flow policy's noise space (DSRL, Wagenmaker et al. 2025): a SAC actor chooses the initial
noise ``w`` the frozen flow policy integrates from, so the policy's weights never change and every chunk it
executes stays one it could have sampled.

:func:`noise_actor` and :func:`noise_qvalue` are the TorchRL networks :class:`~torchrl.objectives.SACLoss`
trains; :class:`NoisePlanner` is the planner that acts with the actor (what
:class:`~aed_rl.modules.ChunkPolicy` calls ``planner.sample`` on). Both read the observation as a
:class:`~aed_rl.modules.ChunkCritic` normalises it (:meth:`~aed_rl.modules.ChunkCritic.observe`).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

from aed_rl.modules.chunk_critic import ChunkCritic
from aed_rl.modules.sampler import FlowMatchingSampler, deterministic_sampling
from aed_rl.modules.sampler_planner import SamplerPlanner

__all__ = ["NOISE_OBSERVATION_KEY", "NOISE_KEY", "NoisePlanner", "noise_actor", "noise_qvalue"]

#: The normalised observation ``[B, D]`` the noise actor and its critic read.
NOISE_OBSERVATION_KEY = "observation"
#: The flattened initial noise ``[B, H d_f]``: the noise-space action.
NOISE_KEY = "action"


def _mlp(in_dim: int, out_dim: int, hidden: int) -> MLP:
    """Two LayerNorm'd hidden layers, as the chunk critic's members."""
    return MLP(in_features=in_dim, out_features=out_dim, num_cells=[hidden, hidden], activation_class=nn.GELU,
               norm_class=nn.LayerNorm, norm_kwargs={"normalized_shape": hidden})


def noise_actor(observation_dim: int, noise_dim: int, *, hidden: int = 256, bound: float = 2.0) -> ProbabilisticActor:
    """``pi(w | o)``: a tanh-squashed Gaussian over the noise ``w`` in ``[-bound, bound]^noise_dim`` (``noise_dim
    = H d_f``), from ``NOISE_OBSERVATION_KEY`` ``[B, D]``; writes ``NOISE_KEY`` ``[B, noise_dim]``."""
    net = nn.Sequential(_mlp(observation_dim, 2 * noise_dim, hidden), NormalParamExtractor())
    module = TensorDictModule(net, in_keys=[NOISE_OBSERVATION_KEY], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=[NOISE_KEY], distribution_class=TanhNormal,
                              distribution_kwargs={"low": -bound, "high": bound}, return_log_prob=False)


def noise_qvalue(observation_dim: int, noise_dim: int, *, hidden: int = 256) -> ValueOperator:
    """``Q_W(o, w)``: one member of the noise-space critic (``SACLoss`` makes its ensemble), reading
    ``NOISE_OBSERVATION_KEY`` and ``NOISE_KEY``; writes ``"state_action_value"`` ``[B, 1]``."""
    return ValueOperator(_mlp(observation_dim + noise_dim, 1, hidden), in_keys=[NOISE_OBSERVATION_KEY, NOISE_KEY])


class NoisePlanner(SamplerPlanner):
    """A chunk planner acting with a noise actor: the flow policy's chunk integrated from the noise the actor
    chooses for the observation (its mean, or a sample with ``greedy=False``; always the mean under a
    deterministic exploration type).

    Args:
        sampler: the frozen flow policy's sampler.
        critic: the chunk critic whose :meth:`~aed_rl.modules.ChunkCritic.read_observation` the actor was
            trained on.
        actor: :func:`noise_actor`, of ``noise_dim = sampler.horizon * sampler.action_dim``.

    Keyword Args:
        greedy: execute the actor's mean noise.
    """

    def __init__(self, sampler: FlowMatchingSampler, critic: ChunkCritic, actor: ProbabilisticActor, *,
                 greedy: bool = True) -> None:
        super().__init__(sampler)
        expected = sampler.horizon * sampler.action_dim
        probe = TensorDict({NOISE_OBSERVATION_KEY: torch.zeros(1, critic.observation_dim)}, batch_size=[1])
        with torch.no_grad():
            found = actor(probe)[NOISE_KEY].shape[-1]
        if found != expected:
            raise ValueError(f"NoisePlanner: the actor chooses {found} noise values, the sampler's chunks start "
                             f"from {sampler.horizon} x {sampler.action_dim} = {expected}")
        self.critic, self.actor, self.greedy = critic, actor, greedy

    @torch.inference_mode()
    def sample(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The executed chunk of each observation ``[B, H, d_f]`` (normalised actions)."""
        observation = self.critic.read_observation(tensordict)
        dist = self.actor.get_dist(tensordict.empty().set(NOISE_OBSERVATION_KEY, observation))
        noise = dist.deterministic_sample if self.greedy or deterministic_sampling() else dist.sample()
        noise = noise.unflatten(-1, (self.horizon, self.action_dim)).to(self.sampler.model.param_dtype)
        return self.sampler.sample(tensordict, noise=noise).clamp(-1.0, 1.0)
