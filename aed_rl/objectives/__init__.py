"""Training objectives of the AED world action model (TorchRL ``LossModule``s).

- :class:`FlowMatchingLoss`: paper Eq. 1, video and action experts;
- :class:`MotionAwareTransitionLoss` and its interval samplers: Sec. 3.2;
- :class:`AEDLoss`, :func:`total_loss`, :class:`LossConfig`,
  :func:`make_aed_loss`: the full objective (Eq. 10) and its ablations (Sec. 4.3);
- :class:`FlatInputLoss`, :func:`make_act_loss`, :func:`make_diffusion_loss`:
  TorchRL's ``ACTLoss`` / ``DiffusionBCLoss`` for the baselines on the same windows;
- :class:`ChunkCriticLoss`: IQL's value and Q terms on chunk transitions (fine-tuning from reward).

One model forward per step: :class:`FlowMatchingLoss` writes the noisy
inputs and the model's outputs (velocities, ``ACTION_HIDDEN_KEY``) into the
input tensordict; :class:`MotionAwareTransitionLoss` reads the hidden states
from that same tensordict. :class:`AEDLoss` runs them in this order.
"""
from aed_rl.objectives.baselines import FlatInputLoss, make_act_loss, make_diffusion_loss
from aed_rl.objectives.chunk_critic import ChunkCriticLoss
from aed_rl.objectives.composite import AEDLoss, total_loss
from aed_rl.objectives.config import ABLATIONS, LossConfig, ablation_loss_config, make_aed_loss
from aed_rl.objectives.flow_matching import FlowMatchingLoss
from aed_rl.objectives.flow_time import GaussianTimeWeight, sample_flow_time
from aed_rl.objectives.interval_samplers import (
    INTERVAL_SAMPLERS,
    CurrentFrameStartSpanSampler,
    FixedWindowSampler,
    IntervalSampler,
    NoIntervalSampler,
    SpanStartSampler,
    StartSpanSampler,
    interval_distribution,
    make_interval_sampler,
)
from aed_rl.objectives.transition import MotionAwareTransitionLoss

__all__ = [
    "ChunkCriticLoss",
    "FlowMatchingLoss",
    "MotionAwareTransitionLoss",
    "AEDLoss",
    "total_loss",
    "LossConfig",
    "ABLATIONS",
    "ablation_loss_config",
    "make_aed_loss",
    "FlatInputLoss",
    "make_act_loss",
    "make_diffusion_loss",
    "GaussianTimeWeight",
    "sample_flow_time",
    "IntervalSampler",
    "StartSpanSampler",
    "CurrentFrameStartSpanSampler",
    "SpanStartSampler",
    "FixedWindowSampler",
    "NoIntervalSampler",
    "interval_distribution",
    "make_interval_sampler",
    "INTERVAL_SAMPLERS",
]
