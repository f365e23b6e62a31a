"""Flow-matching loss of the video and action experts (paper Sec. 3.1, Eq. 1)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from aed_rl import keys
from aed_rl.objectives.common import AEDLossModule
from aed_rl.objectives.flow_time import sample_flow_time

__all__ = ["FlowMatchingLoss"]


class FlowMatchingLoss(AEDLossModule):
    """Flow-matching loss ``L_FM = lambda_v L_v + lambda_a L_a`` (paper Eq. 1).

    For each expert ``e`` (video ``v``, action ``a``) and each sample the loss
    draws its own flow time ``tau_e`` from the shifted-uniform schedule and
    noise ``eps ~ N(0, I)``, builds ``x_e^tau = (1 - tau_e) x_e + tau_e eps``,
    runs the world model once and regresses its velocity on ``eps - x_e``:

    ``L_e = sum w(tau_e) m ||v_e - (eps - x_e)||^2 / sum m``

    averaged over the unpadded elements ``m`` (padded action steps and padded
    future frames carry no loss, nor do the samples the loss mask drops) with
    an optional per-time weight ``w``
    (:class:`~aed_rl.objectives.GaussianTimeWeight`, mean 1 under the
    schedule; ``w = 1`` by default).

    TorchRL's loss contracts hold (:class:`~aed_rl.objectives.common.AEDLossModule`):
    ``reduction``, ``loss_mask_key`` (``("collector", "mask")`` by default),
    any batch size, ``select_out_keys``, ``reset_parameters_recursive``.

    **Side effect, by design.** The noisy inputs, the flow times and every
    output of the world model (velocities and ``ACTION_HIDDEN_KEY``) are
    written into the *input* tensordict. The motion-aware transition loss
    reads the action hidden states from there, so running this loss and then
    :class:`~aed_rl.objectives.MotionAwareTransitionLoss` on the same
    tensordict (what :class:`~aed_rl.objectives.AEDLoss` does) costs one
    forward of the world model, not two.

    Args:
        world_model (TensorDictModule): reads the clean conditioning entries
            and the noisy inputs/times, writes the velocities (and the action
            hidden states). Any module that honours the keys works.

    Keyword Args:
        action_weight (float): ``lambda_a``. Default 1.
        video_weight (float): ``lambda_v``. Default 1.
        video (bool): compute the video term. With ``False`` (action-only
            training) noisy video inputs are still written when the model
            reads them (the AED model's contract needs them and the actions
            attend to the video expert), but the video velocity is neither
            read nor penalised; a model without ``noisy_latent`` among its
            ``in_keys`` (an action-only policy) gets no video inputs at all.
        tau_shift (float): shift ``s`` of the schedule; ``1.0`` is plain U(0, 1).
            Default 5 (Fast-WAM).
        time_weight (nn.Module, optional): maps ``tau [*B]`` to per-sample
            weights ``[*B]``; ``None`` weights all times equally.
        reduction (str): ``"mean"`` (the formula above: the mean over every
            unpadded element of the batch), or per sample as TorchRL's losses
            reduce: ``"none"`` gives each sample's weighted mean squared error
            over its unpadded elements, ``[*B]`` (0 where masked), ``"sum"``
            their sum. Without padding ``"mean"`` is the mean of ``"none"``.

    Keys (``set_keys``): see :class:`FlowMatchingLoss._AcceptedKeys`.

    Output (batch size ``[]``): ``loss_action_fm`` (``lambda_a L_a``),
    ``loss_video_fm`` (``lambda_v L_v``, when ``video``), and untrained
    metrics ``action_fm_mse`` / ``video_fm_mse`` (plain masked MSE: no
    ``lambda``, no time weight) and ``action_tau_mean`` / ``video_tau_mean``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from aed_rl import keys
        >>> class Velocity(torch.nn.Module):  # stand-in world model
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.a, self.v = torch.nn.Linear(3, 3), torch.nn.Linear(5, 5)
        ...     def forward(self, noisy_action, noisy_latent):
        ...         return self.a(noisy_action), self.v(noisy_latent)
        >>> model = TensorDictModule(
        ...     Velocity(), in_keys=[keys.NOISY_ACTION_KEY, keys.NOISY_LATENT_KEY],
        ...     out_keys=[keys.ACTION_VELOCITY_KEY, keys.VIDEO_VELOCITY_KEY])
        >>> loss = FlowMatchingLoss(model)
        >>> data = TensorDict({
        ...     keys.ACTION_CHUNK_KEY: torch.randn(4, 8, 3),
        ...     keys.ACTION_IS_PAD_KEY: torch.zeros(4, 8, dtype=torch.bool),
        ...     keys.FUTURE_LATENT_KEY: torch.randn(4, 2, 6, 5),
        ... }, batch_size=[4])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action_fm', 'loss_video_fm']
        >>> (out["loss_action_fm"] + out["loss_video_fm"]).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action (NestedKey): clean action chunk ``x_a`` ``[*B, H, d_f]``.
            action_is_pad (NestedKey): ``bool [*B, H]``, True = padded step
                (absent = nothing padded).
            latent (NestedKey): clean future video latents ``x_v``
                ``[*B, V, R, c_z]``.
            latent_is_pad (NestedKey): ``bool [*B, V]``, True = padded frame
                (absent = nothing padded).
            noisy_action, action_tau, noisy_latent, video_tau (NestedKey):
                where the loss writes ``x_a^tau [*B, H, d_f]``, ``tau_a [*B]``,
                ``x_v^tau [*B, V, R, c_z]``, ``tau_v [*B]`` for the model.
            action_velocity, video_velocity (NestedKey): where the model
                writes its velocities (same shapes as the targets).
        """

        action: NestedKey = keys.ACTION_CHUNK_KEY
        action_is_pad: NestedKey = keys.ACTION_IS_PAD_KEY
        latent: NestedKey = keys.FUTURE_LATENT_KEY
        latent_is_pad: NestedKey = keys.FUTURE_IS_PAD_KEY
        noisy_action: NestedKey = keys.NOISY_ACTION_KEY
        action_tau: NestedKey = keys.ACTION_TAU_KEY
        noisy_latent: NestedKey = keys.NOISY_LATENT_KEY
        video_tau: NestedKey = keys.VIDEO_TAU_KEY
        action_velocity: NestedKey = keys.ACTION_VELOCITY_KEY
        video_velocity: NestedKey = keys.VIDEO_VELOCITY_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    world_model: TensorDictModule
    world_model_params: TensorDictParams
    target_world_model_params: TensorDictParams

    def __init__(
        self,
        world_model: TensorDictModule,
        *,
        action_weight: float = 1.0,
        video_weight: float = 1.0,
        video: bool = True,
        tau_shift: float = 5.0,
        time_weight: nn.Module | None = None,
        reduction: str = "mean",
    ) -> None:
        for name, value in (("action_weight", action_weight), ("video_weight", video_weight)):
            if value < 0:
                raise ValueError(f"FlowMatchingLoss: {name} must be >= 0, got {value}")
        if tau_shift <= 0:
            raise ValueError(f"FlowMatchingLoss: tau_shift must be > 0, got {tau_shift}")
        # the weight's mean-1 normalisation is computed under its own schedule
        if time_weight is not None and getattr(time_weight, "shift", tau_shift) != tau_shift:
            raise ValueError(
                f"FlowMatchingLoss: time_weight was normalised for shift={time_weight.shift}, "
                f"but tau_shift={tau_shift}"
            )
        super().__init__(reduction=reduction)
        self.convert_to_functional(world_model, "world_model")
        self.action_weight = float(action_weight)
        self.video_weight = float(video_weight)
        self.video = bool(video)
        self.tau_shift = float(tau_shift)
        self.time_weight = time_weight

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        model_in = [key for key in self.world_model.in_keys if key not in self._written_keys()]
        video = [k.latent, k.latent_is_pad] if self._video_inputs else []
        return list(dict.fromkeys([k.action, k.action_is_pad, *video, *model_in]))

    def _default_out_keys(self) -> list[str]:
        out = ["loss_action_fm", "action_fm_mse", "action_tau_mean"]
        if self.video:
            out += ["loss_video_fm", "video_fm_mse", "video_tau_mean"]
        return out

    @property
    def _video_inputs(self) -> bool:
        """Whether the model gets noisy video latents: for the video term, or because it reads them anyway."""
        return self.video or self.tensor_keys.noisy_latent in self.world_model.in_keys

    def _written_keys(self) -> set[NestedKey]:
        k = self.tensor_keys
        return {k.noisy_action, k.action_tau, k.noisy_latent, k.video_tau}

    def _noise(self, tensordict: TensorDictBase, clean_key: NestedKey, noisy_key: NestedKey,
               tau_key: NestedKey, event_dims: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Write ``x^tau`` and ``tau`` for one expert; return ``(eps - x, tau)``."""
        clean = tensordict.get(clean_key, None)
        if clean is None:
            raise ValueError(f"FlowMatchingLoss: missing the clean target {clean_key!r} in the input")
        if clean.ndim != 1 + event_dims:
            raise ValueError(
                f"FlowMatchingLoss: {clean_key!r} has shape {list(clean.shape[1:])} after the batch dims; "
                f"expected {event_dims} dims"
            )
        batch = clean.shape[:1]
        tau = sample_flow_time(batch, shift=self.tau_shift, device=clean.device, dtype=clean.dtype)
        eps = torch.randn_like(clean)
        tau_b = tau.reshape(*batch, *(1,) * event_dims)
        tensordict.set(noisy_key, (1 - tau_b) * clean + tau_b * eps)
        tensordict.set(tau_key, tau)
        return eps - clean, tau

    def _masked_error(self, tensordict: TensorDictBase, velocity_key: NestedKey, target: torch.Tensor,
                      pad_key: NestedKey, tau: torch.Tensor, keep: torch.Tensor | None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(time-weighted loss [reduced], plain MSE)`` over the unpadded elements of the ``keep`` samples."""
        velocity = tensordict.get(velocity_key, None)
        if velocity is None:
            raise ValueError(f"FlowMatchingLoss: the world model did not write {velocity_key!r}")
        if velocity.shape != target.shape:
            raise ValueError(
                f"FlowMatchingLoss: {velocity_key!r} has shape {tuple(velocity.shape)}, "
                f"expected the target's {tuple(target.shape)}"
            )
        error = (velocity - target).pow(2)
        pad = tensordict.get(pad_key, None)
        valid = torch.ones(error.shape[: tau.ndim + 1], dtype=torch.bool, device=error.device)
        if pad is not None:
            if pad.shape != valid.shape:
                raise ValueError(
                    f"FlowMatchingLoss: {pad_key!r} has shape {tuple(pad.shape)}, expected {tuple(valid.shape)}"
                )
            valid = ~pad
        if keep is not None:
            valid = valid & keep[:, None]
        valid = valid.reshape(*valid.shape, *(1,) * (error.ndim - valid.ndim)).expand_as(error)
        # select, not multiply: padded targets may hold garbage (nan * 0 = nan)
        error = torch.where(valid, error, torch.zeros_like(error))
        mse = (error.sum() / valid.sum().clamp_min(1)).detach()
        if self.time_weight is not None:
            error = self.time_weight(tau).reshape(*tau.shape, *(1,) * (error.ndim - tau.ndim)) * error
        if self.reduction == "mean":  # over every unpadded element of the batch: the formula above
            return error.sum() / valid.sum().clamp_min(1), mse
        per_sample = error.flatten(1).sum(1) / valid.flatten(1).sum(1).clamp_min(1)  # [B], 0 where masked
        return self._reduce(per_sample, valid.flatten(1).any(1)), mse

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Noise the targets, run the world model once, return the FM terms.

        Args:
            tensordict: a batch (any batch size) with the clean targets and the
                model's conditioning entries; receives the noisy inputs, the
                flow times and the model's outputs in place.

        Returns:
            A tensordict with batch size ``[]`` (see the class docstring).
        """
        k = self.tensor_keys
        flat = self._flat(tensordict)
        keep = self._sample_mask(flat)
        action_target, action_tau = self._noise(flat, k.action, k.noisy_action, k.action_tau, 2)
        if self._video_inputs:
            video_target, video_tau = self._noise(flat, k.latent, k.noisy_latent, k.video_tau, 3)
        with self.world_model_params.to_module(self.world_model, preserve_module_state=False):
            self.world_model(flat)
        if flat is not tensordict:  # the written entries, in the input's batch shape
            tensordict.update(flat.reshape(tensordict.batch_size))

        action_loss, action_mse = self._masked_error(
            flat, k.action_velocity, action_target, k.action_is_pad, action_tau, keep
        )
        out = {
            "loss_action_fm": self.action_weight * action_loss,
            "action_fm_mse": action_mse,
            "action_tau_mean": action_tau.mean().detach(),
        }
        if self.video:
            video_loss, video_mse = self._masked_error(
                flat, k.video_velocity, video_target, k.latent_is_pad, video_tau, keep
            )
            out.update(
                loss_video_fm=self.video_weight * video_loss,
                video_fm_mse=video_mse,
                video_tau_mean=video_tau.mean().detach(),
            )
        if self.reduction == "none":
            out.update({name: out[name].reshape(tensordict.batch_size)
                        for name in ("loss_action_fm", "loss_video_fm") if name in out})
        return TensorDict(out, batch_size=[])
