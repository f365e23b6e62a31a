"""Motion-aware transition (MT) loss (paper Sec. 3.2, Eq. 7, Theorem 1)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import nn

from aed_rl import keys
from aed_rl.objectives.common import AEDLossModule
from aed_rl.objectives.interval_samplers import IntervalSampler, StartSpanSampler

__all__ = ["MotionAwareTransitionLoss", "target_projection_matrix"]

#: The seed of :func:`target_projection_matrix`: the projection is fixed, the same in every run.
TARGET_PROJECTION_SEED = 0


def target_projection_matrix(dim: int) -> torch.Tensor:
    """The fixed orthogonal ``dim x dim`` matrix the reference code passes its MT targets through (the Q of a QR
    decomposition of a Gaussian matrix drawn from seed :data:`TARGET_PROJECTION_SEED`, float64, its columns'
    signs fixed by ``R``'s diagonal).

    Examples:
        >>> q = target_projection_matrix(5)
        >>> bool(torch.allclose(q @ q.T, torch.eye(5, dtype=q.dtype), atol=1e-12))
        True
    """
    gaussian = torch.randn(dim, dim, generator=torch.Generator().manual_seed(TARGET_PROJECTION_SEED),
                           dtype=torch.float64)
    q, r = torch.linalg.qr(gaussian)
    return q * torch.sign(torch.diagonal(r))


class MotionAwareTransitionLoss(AEDLossModule):
    """``lambda_m L_MT``: predict frozen-feature changes from action hidden states.

    Per sample, an interval ``(r, Delta)`` is drawn by the interval sampler
    (default Start->Span); with ``k = H / V`` action steps per visual interval
    (so the feature frames must be ``k`` steps apart: :class:`~aed_rl.data.WindowSampler`
    spaces them by ``history / V``, which is ``k`` when ``horizon == history``):

    - ``h_{t'} = features[:, r]``, target ``Delta h = features[:, r + Delta] - features[:, r]``
      (frozen-encoder features, detached: no gradient reaches the encoder);
    - ``u = hidden[:, r k : (r + Delta) k]``, the action expert's final hidden
      states of the ``k Delta`` actions that move frame ``t + r k`` to
      ``t + (r + Delta) k``, padded to the batch's longest span and masked by
      ``u_valid`` (False past the span and on padded actions);
    - ``Delta h_hat = G(h_{t'}, u, u_valid)`` and
      ``L_MT = mean_samples ||Delta h_hat - Delta h||_F^2 / (B_z d_z)``.

    Gradients reach ``G`` and, through ``u``, whatever wrote the hidden states
    (the action expert and the AED). Samples whose interval does not fit
    their unpadded future frames, whose actions in the span are all
    padded, or that the loss mask drops are left out of the mean (and ``G``
    never sees them).

    TorchRL's loss contracts hold (:class:`~aed_rl.objectives.common.AEDLossModule`):
    ``reduction``, ``loss_mask_key`` (``("collector", "mask")`` by default),
    any batch size, ``select_out_keys``, ``reset_parameters_recursive``.

    The hidden states are *read*, not computed: run
    :class:`~aed_rl.objectives.FlowMatchingLoss` first on the same tensordict
    (it leaves the model's outputs there), or use
    :class:`~aed_rl.objectives.AEDLoss`, which does exactly that.

    Args:
        transition_predictor (nn.Module): ``G(h [N, B_z, d_z], u [N, S, d_a],
            u_valid bool [N, S]) -> [N, B_z, d_z]`` (the model exposes it as
            ``model.transition_predictor``). A predictor whose attribute
            ``reads_positions`` is True also gets ``positions: long [N, S]``, each
            action's step in the chunk (the reference code's learned positions).

    Keyword Args:
        weight (float): ``lambda_m`` (paper 0.01); ``loss_transition`` is
            already multiplied by it.
        interval_sampler (IntervalSampler, optional): default
            :class:`~aed_rl.objectives.StartSpanSampler`.
        loss_type (str): ``"mse"`` (the paper's Eq. 7) or ``"normalized_mse"``
            (the reference code: prediction and target L2-normalised per
            feature token over ``d_z`` before the MSE).
        target_projection (bool): pass the frozen features through a fixed orthogonal projection
            (:func:`target_projection_matrix`) and a LayerNorm without affine, per token, before the
            changes are taken, as the reference code does (it pairs them with ``"normalized_mse"``).
        reduction (str): ``"mean"`` over the valid samples (the formula above),
            ``"sum"``, or ``"none"`` (``[*B]``, zero for the samples left out).

    Keys (``set_keys``): see :class:`MotionAwareTransitionLoss._AcceptedKeys`.

    Output (batch size ``[]``): ``loss_transition`` (``lambda_m L_MT``) and
    metrics ``transition_mse`` (unweighted ``L_MT``),
    ``transition_valid_fraction`` and ``transition_span_mean``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from aed_rl import keys
        >>> class Predictor(torch.nn.Module):  # stand-in G: mean-pooled u, projected
        ...     def __init__(self, d_z, d_a):
        ...         super().__init__()
        ...         self.proj = torch.nn.Linear(d_a, d_z)
        ...     def forward(self, h, u, u_valid):
        ...         w = u_valid.unsqueeze(-1).float()
        ...         pooled = (u * w).sum(1) / w.sum(1)
        ...         return h * 0 + self.proj(pooled).unsqueeze(1)
        >>> loss = MotionAwareTransitionLoss(Predictor(d_z=6, d_a=4))
        >>> hidden = torch.randn(3, 8, 4, requires_grad=True)  # H=8
        >>> data = TensorDict({
        ...     keys.TRANSITION_FEATURES_KEY: torch.randn(3, 5, 2, 6),  # V=4, B_z=2
        ...     keys.ACTION_HIDDEN_KEY: hidden,
        ... }, batch_size=[3])
        >>> out = loss(data)
        >>> out["loss_transition"].backward()
        >>> hidden.grad is not None
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            transition_features (NestedKey): frozen features of frames
                ``t, t+k, ..., t+V k`` ``[*B, V+1, B_z, d_z]``.
            action_hidden (NestedKey): action-token hidden states ``[*B, H, d_a]``.
            action_is_pad (NestedKey): ``bool [*B, H]`` (absent = nothing padded).
            future_is_pad (NestedKey): ``bool [*B, V]`` for frames
                ``t+k, ..., t+V k`` (absent = nothing padded); frames from the
                first padded one on are unusable.
        """

        transition_features: NestedKey = keys.TRANSITION_FEATURES_KEY
        action_hidden: NestedKey = keys.ACTION_HIDDEN_KEY
        action_is_pad: NestedKey = keys.ACTION_IS_PAD_KEY
        future_is_pad: NestedKey = keys.FUTURE_IS_PAD_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    transition_predictor: nn.Module
    transition_predictor_params: TensorDictParams
    target_transition_predictor_params: TensorDictParams

    def __init__(
        self,
        transition_predictor: nn.Module,
        *,
        weight: float = 0.01,
        interval_sampler: IntervalSampler | None = None,
        loss_type: Literal["mse", "normalized_mse"] = "mse",
        target_projection: bool = False,
        reduction: str = "mean",
    ) -> None:
        if weight < 0:
            raise ValueError(f"MotionAwareTransitionLoss: weight must be >= 0, got {weight}")
        if loss_type not in ("mse", "normalized_mse"):
            raise ValueError(
                f"MotionAwareTransitionLoss: loss_type must be 'mse' or 'normalized_mse', got {loss_type!r}"
            )
        interval_sampler = StartSpanSampler() if interval_sampler is None else interval_sampler
        if not isinstance(interval_sampler, IntervalSampler):
            raise TypeError(
                f"MotionAwareTransitionLoss: interval_sampler must be an IntervalSampler, "
                f"got {type(interval_sampler).__name__}"
            )
        super().__init__(reduction=reduction)
        self.convert_to_functional(transition_predictor, "transition_predictor")
        self.weight = float(weight)
        self.interval_sampler = interval_sampler
        self.loss_type = loss_type
        self.target_projection = bool(target_projection)
        self._projections: dict[tuple[int, torch.device, torch.dtype], torch.Tensor] = {}

    def _default_out_keys(self) -> list[str]:
        return ["loss_transition", "transition_mse", "transition_valid_fraction", "transition_span_mean"]

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.transition_features, k.action_hidden, k.action_is_pad, k.future_is_pad]

    def _inputs(self, tensordict: TensorDictBase):
        """Flattened ``(features [B, V+1, B_z, d_z], hidden [B, H, d_a], action_pad [B, H], num_frames [B])``."""
        k = self.tensor_keys
        flat = self._flat(tensordict)
        features = flat.get(k.transition_features, None)
        hidden = flat.get(k.action_hidden, None)
        if features is None:
            raise ValueError(f"MotionAwareTransitionLoss: missing the frozen features {k.transition_features!r}")
        if hidden is None:
            raise ValueError(
                f"MotionAwareTransitionLoss: missing the action hidden states {k.action_hidden!r}; "
                "run FlowMatchingLoss on this tensordict first (it leaves the model outputs in it) or use AEDLoss"
            )
        if features.ndim != 4 or hidden.ndim != 3:
            raise ValueError(
                f"MotionAwareTransitionLoss: {k.transition_features!r} {list(features.shape[1:])} and "
                f"{k.action_hidden!r} {list(hidden.shape[1:])} after the batch dims must be "
                "[V+1, B_z, d_z] and [H, d_a]"
            )
        features = features.detach()  # frozen encoder: no gradient
        if self.target_projection:
            features = self._project_targets(features)
        intervals, horizon = features.shape[1] - 1, hidden.shape[1]
        if intervals < 1 or horizon % intervals:
            raise ValueError(
                f"MotionAwareTransitionLoss: the chunk length H={horizon} ({k.action_hidden!r}) must be a "
                f"multiple of V={intervals} (frames in {k.transition_features!r} minus one)"
            )
        action_pad = self._mask(flat, k.action_is_pad, (len(hidden), horizon), hidden.device)
        frame_pad = self._mask(flat, k.future_is_pad, (len(hidden), intervals), hidden.device)
        # usable frames: those before the first padded one, none in the samples the loss mask drops
        num_frames = (~frame_pad).long().cumprod(-1).sum(-1)
        keep = self._sample_mask(flat)
        if keep is not None:
            num_frames = num_frames * keep.to(num_frames.device)
        return features, hidden, action_pad, num_frames

    def _project_targets(self, features: torch.Tensor) -> torch.Tensor:
        """``LayerNorm(h Q)`` per feature token (no affine), ``Q`` a fixed ``d_z x d_z`` orthogonal matrix
        (:func:`target_projection_matrix`)."""
        dim = features.shape[-1]
        cache_key = (dim, features.device, features.dtype)
        if cache_key not in self._projections:
            self._projections[cache_key] = target_projection_matrix(dim).to(features.device, features.dtype)
        return F.layer_norm(features @ self._projections[cache_key], (dim,))

    @staticmethod
    def _mask(tensordict: TensorDictBase, key: NestedKey, shape: tuple[int, ...], device) -> torch.Tensor:
        mask = tensordict.get(key, None)
        if mask is None:
            return torch.zeros(shape, dtype=torch.bool, device=device)
        if tuple(mask.shape) != tuple(shape) or mask.dtype != torch.bool:
            raise ValueError(
                f"MotionAwareTransitionLoss: {key!r} must be bool {tuple(shape)} (batch flattened), "
                f"got {mask.dtype} {tuple(mask.shape)}"
            )
        return mask

    def num_frames(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Usable future frames per (flattened) sample, ``long [B]``."""
        return self._inputs(tensordict)[3]

    def predict_change(
        self, tensordict: TensorDictBase, start: torch.Tensor, span: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``Delta h_hat`` and ``Delta h`` for given intervals.

        Args:
            tensordict: the batch (features and hidden states present).
            start, span: ``long [B]``, ``r`` and ``Delta`` per flattened sample.

        Returns:
            ``(prediction, target, valid)``: ``prediction`` and ``target`` are
            ``[N, B_z, d_z]`` for the ``N`` samples where ``valid`` (``bool [B]``).
        """
        features, hidden, action_pad, num_frames = self._inputs(tensordict)
        if start.shape != num_frames.shape or span.shape != num_frames.shape:
            raise ValueError(
                f"MotionAwareTransitionLoss: start {tuple(start.shape)} and span {tuple(span.shape)} "
                f"must both be [{num_frames.numel()}]"
            )
        k = hidden.shape[1] // (features.shape[1] - 1)
        valid = (span >= 1) & (start >= 0) & (start + span <= num_frames)
        steps = torch.arange(k * int(span.max().clamp_min(1)), device=hidden.device)
        index = (start.unsqueeze(-1) * k + steps).clamp(0, hidden.shape[1] - 1)  # [B, S]
        u_valid = (steps < span.unsqueeze(-1) * k) & ~action_pad.gather(1, index)
        valid &= u_valid.any(-1)  # G cannot attend to nothing
        rows = valid.nonzero().squeeze(-1)
        start, end, index, u_valid = start[rows], (start + span)[rows], index[rows], u_valid[rows]
        h_start = features[rows, start]
        target = features[rows, end] - h_start
        u = hidden[rows].gather(1, index.unsqueeze(-1).expand(-1, -1, hidden.shape[-1]))
        if rows.numel() == 0:
            return target, target, valid
        with self.transition_predictor_params.to_module(self.transition_predictor, preserve_module_state=False):
            positions = (index,) if getattr(self.transition_predictor, "reads_positions", False) else ()
            prediction = self.transition_predictor(h_start, u, u_valid, *positions)
        if prediction.shape != target.shape:
            raise ValueError(
                f"MotionAwareTransitionLoss: the transition predictor returned {tuple(prediction.shape)}, "
                f"expected Delta h's {tuple(target.shape)}"
            )
        return prediction, target, valid

    def sample_losses(
        self, tensordict: TensorDictBase, start: torch.Tensor, span: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample ``||Delta h_hat - Delta h||_F^2 / (B_z d_z)`` (unweighted).

        Returns:
            ``(losses [N], valid bool [B])`` for the given intervals.
        """
        prediction, target, valid = self.predict_change(tensordict, start, span)
        if self.loss_type == "normalized_mse":
            prediction, target = F.normalize(prediction, dim=-1), F.normalize(target, dim=-1)
        return (prediction - target).pow(2).mean((-2, -1)), valid

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Sample an interval per sample and return the MT terms (see the class docstring)."""
        start, span = self.interval_sampler.sample(self.num_frames(tensordict))
        losses, valid = self.sample_losses(tensordict, start, span)
        mse = losses.mean() if losses.numel() else losses.new_zeros(())
        if self.reduction == "mean":
            loss = mse  # the mean over the valid samples, summed in their order (as before the reductions)
        else:
            per_sample = losses.new_zeros(valid.shape)
            per_sample[valid] = losses
            loss = self._reduce(per_sample, valid)
            if self.reduction == "none":
                loss = loss.reshape(tensordict.batch_size)
        span_mean = span[valid].float().mean() if valid.any() else torch.zeros((), device=span.device)
        return TensorDict(
            {
                "loss_transition": self.weight * loss,
                "transition_mse": mse.detach(),
                "transition_valid_fraction": valid.float().mean(),
                "transition_span_mean": span_mean,
            },
            batch_size=[],
        )
