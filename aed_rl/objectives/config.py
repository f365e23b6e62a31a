"""Which losses run, with which weights: a validated configuration and its factory.

The paper's ablations (Sec. 4.3, App. H) are configurations of the model and
of the losses. On the loss side all three drop MT; -VC and -AED also change
the model (no visual conditioning of the prefix / no AED prefix), which the
model's own configuration selects:

=========  =======================================  ======================
ablation   losses                                   model
=========  =======================================  ======================
full       FM + lambda_m MT (Start->Span)           AED prefix with VC
-MT        FM only (``interval_sampler="none"``)    unchanged
-VC        FM only                                  AED prefix without VC
-AED       FM only                                  no AED prefix
=========  =======================================  ======================
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from tensordict.nn import TensorDictModule
from torch import nn

from aed_rl.objectives.composite import AEDLoss
from aed_rl.objectives.flow_matching import FlowMatchingLoss
from aed_rl.objectives.flow_time import GaussianTimeWeight
from aed_rl.objectives.interval_samplers import INTERVAL_SAMPLERS, make_interval_sampler
from aed_rl.objectives.transition import MotionAwareTransitionLoss

__all__ = ["LossConfig", "ABLATIONS", "ablation_loss_config", "make_aed_loss"]


@dataclass(frozen=True)
class LossConfig:
    """Weights and switches of the training objective (defaults: the paper's).

    Attributes:
        action_weight: ``lambda_a``.
        video_weight: ``lambda_v``.
        video: train the video expert's flow matching (False: action-only).
        tau_shift: shift ``s`` of the flow-time schedule (1.0 = plain uniform).
        time_weighting: weight the FM loss by a Gaussian bump in ``tau``.
        time_weight_center: the bump's centre.
        time_weight_width: the bump's standard deviation.
        time_weight_subtract_minimum: subtract the bump's minimum over ``[0, 1]``, so the weight is 0 at both
            ends (with the default centre and width: the Fast-WAM reference code's training weight,
            :class:`~aed_rl.objectives.GaussianTimeWeight`).
        transition_weight: ``lambda_m``.
        interval_sampler: ``start_span`` | ``start_span_from_current`` (the reference code's: from the
            current frame, one interval per batch) | ``span_start`` | ``fixed`` | ``none``; ``none`` turns the
            MT loss off.
        fixed_start: ``r`` of the ``fixed`` sampler.
        fixed_span: ``Delta`` of the ``fixed`` sampler (None: to the last frame).
        transition_loss: ``mse`` (paper) | ``normalized_mse`` (reference code).
        transition_target_projection: the MT targets through a fixed orthogonal projection and a
            non-affine LayerNorm first (reference code; :class:`~aed_rl.objectives.MotionAwareTransitionLoss`).

    Examples:
        >>> LossConfig().transition
        True
        >>> LossConfig(interval_sampler="none").transition
        False
        >>> LossConfig(transition_weight=-1.0)
        Traceback (most recent call last):
            ...
        ValueError: LossConfig: transition_weight must be a finite float >= 0, got -1.0
    """

    action_weight: float = 1.0
    video_weight: float = 1.0
    video: bool = True
    tau_shift: float = 5.0
    time_weighting: bool = False
    time_weight_center: float = 0.5
    time_weight_width: float = 0.5
    time_weight_subtract_minimum: bool = False
    transition_weight: float = 0.01
    interval_sampler: str = "start_span"
    fixed_start: int = 1
    fixed_span: int | None = None
    transition_loss: Literal["mse", "normalized_mse"] = "mse"
    transition_target_projection: bool = False

    def __post_init__(self) -> None:
        for name in ("action_weight", "video_weight", "transition_weight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < float("inf"):
                raise ValueError(f"LossConfig: {name} must be a finite float >= 0, got {value!r}")
        if not 0 < self.tau_shift < float("inf"):
            raise ValueError(f"LossConfig: tau_shift must be a finite float > 0, got {self.tau_shift!r}")
        if not 0 <= self.time_weight_center <= 1 or not self.time_weight_width > 0:
            raise ValueError(
                "LossConfig: time_weight_center must be in [0, 1] and time_weight_width > 0, got "
                f"{self.time_weight_center!r}, {self.time_weight_width!r}"
            )
        if self.interval_sampler not in INTERVAL_SAMPLERS:
            raise ValueError(
                f"LossConfig: interval_sampler must be one of {sorted(INTERVAL_SAMPLERS)}, "
                f"got {self.interval_sampler!r}"
            )
        if self.transition and self.transition_weight == 0:
            raise ValueError(
                "LossConfig: transition_weight=0 with an interval sampler computes MT for nothing; "
                "set interval_sampler='none' to turn MT off"
            )
        if self.transition_loss not in ("mse", "normalized_mse"):
            raise ValueError(
                f"LossConfig: transition_loss must be 'mse' or 'normalized_mse', got {self.transition_loss!r}"
            )
        if self.interval_sampler == "fixed":
            make_interval_sampler("fixed", start=self.fixed_start, span=self.fixed_span)  # validates

    @property
    def transition(self) -> bool:
        """Whether the MT loss runs."""
        return self.interval_sampler != "none"

    def replace(self, **changes) -> "LossConfig":
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)


#: Names of the paper's ablations (Table 3, LIBERO-10: 97.4 / 96.8 / 95.6 / 94.8).
ABLATIONS = ("full", "-MT", "-VC", "-AED")


def ablation_loss_config(name: str, base: LossConfig | None = None) -> LossConfig:
    """The loss side of ablation ``name`` (see the module docstring for the model side).

    Examples:
        >>> ablation_loss_config("-VC").interval_sampler
        'none'
    """
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; expected one of {ABLATIONS}")
    base = LossConfig() if base is None else base
    return base if name == "full" else base.replace(interval_sampler="none")


def make_aed_loss(
    world_model: TensorDictModule, config: LossConfig, transition_predictor: nn.Module | None = None, *,
    reduction: str = "mean",
) -> AEDLoss:
    """Build the objective that ``config`` selects.

    Args:
        world_model: the world model (see :class:`FlowMatchingLoss`).
        config: which losses run and their weights.
        transition_predictor: ``G``; defaults to ``world_model.transition_predictor``
            (searched on the TensorDictModule, then on its ``.module``).

    Keyword Args:
        reduction: both losses' (TorchRL's ``"none"`` | ``"mean"`` | ``"sum"``).

    Examples:
        >>> from aed_rl.config import get_preset
        >>> from aed_rl.modules import AEDWorldActionModel
        >>> model = AEDWorldActionModel.from_config(get_preset("tiny"), action_dim=4, state_dim=5,
        ...     latent_channels=8, latent_tokens=6, text_dim=12, transition_dim=16)
        >>> make_aed_loss(model, LossConfig()).transition.transition_predictor is model.transition_predictor
        True
        >>> make_aed_loss(model, ablation_loss_config("-MT")).transition is None
        True
    """
    time_weight = (
        GaussianTimeWeight(config.time_weight_center, config.time_weight_width, shift=config.tau_shift,
                           subtract_minimum=config.time_weight_subtract_minimum)
        if config.time_weighting
        else None
    )
    flow_matching = FlowMatchingLoss(
        world_model,
        action_weight=config.action_weight,
        video_weight=config.video_weight,
        video=config.video,
        tau_shift=config.tau_shift,
        time_weight=time_weight,
        reduction=reduction,
    )
    if not config.transition:
        return AEDLoss(flow_matching)
    if transition_predictor is None:
        transition_predictor = getattr(world_model, "transition_predictor", None) or getattr(
            getattr(world_model, "module", None), "transition_predictor", None
        )
    if transition_predictor is None:
        raise TypeError(
            "make_aed_loss: MT is on but the world model has no `transition_predictor`; "
            "pass one or set interval_sampler='none'"
        )
    sampler_kwargs = {"start": config.fixed_start, "span": config.fixed_span} if config.interval_sampler == "fixed" else {}
    transition = MotionAwareTransitionLoss(
        transition_predictor,
        weight=config.transition_weight,
        interval_sampler=make_interval_sampler(config.interval_sampler, **sampler_kwargs),
        loss_type=config.transition_loss,
        target_projection=config.transition_target_projection,
        reduction=reduction,
    )
    return AEDLoss(flow_matching, transition)
