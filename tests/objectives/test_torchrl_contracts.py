"""TorchRL's generic LossModule contracts on every aed_rl loss (issue 18, item 14).

``reset_parameters_recursive`` as TorchRL's ``LossModuleTestBase.reset_parameters_recursive_test`` checks it
(shift every parameter by 1000, reset, every one changed; here per tensor and per element), ``reduction``
with TorchRL's semantics, the ``("collector", "mask")`` loss mask, batches ``[]`` and ``[2, 3]``, and
``select_out_keys``.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from test_with_world_model import _make_batch, _make_model
from torch import nn

from aed_rl import keys as K
from aed_rl.modules import FlatObservation, make_act_actor, make_diffusion_actor
from aed_rl.objectives import (
    AEDLoss,
    FixedWindowSampler,
    FlowMatchingLoss,
    LossConfig,
    MotionAwareTransitionLoss,
    make_act_loss,
    make_aed_loss,
    make_diffusion_loss,
    total_loss,
)

MASK = ("collector", "mask")
H, D_F, V, R, C_Z = 3, 2, 2, 4, 3


# -- flow matching with a velocity whose error is known whatever the noise ---------------------------
class _Offset(nn.Module):
    """The exact velocity ``(x^tau - x) / tau = eps - x`` plus ``x``: every squared error is ``x^2``."""

    def forward(self, action, noisy_action, action_tau, latent, noisy_latent, video_tau):
        return ((noisy_action - action) / action_tau[:, None, None] + action,
                (noisy_latent - latent) / video_tau[:, None, None, None] + latent)


def _offset_loss(**kwargs) -> FlowMatchingLoss:
    model = TensorDictModule(
        _Offset(), in_keys=[K.ACTION_CHUNK_KEY, K.NOISY_ACTION_KEY, K.ACTION_TAU_KEY, K.FUTURE_LATENT_KEY,
                            K.NOISY_LATENT_KEY, K.VIDEO_TAU_KEY],
        out_keys=[K.ACTION_VELOCITY_KEY, K.VIDEO_VELOCITY_KEY])
    return FlowMatchingLoss(model, tau_shift=1.0, **kwargs)


def _fm_data(batch: int = 4) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    action_pad = torch.zeros(batch, H, dtype=torch.bool)
    action_pad[0, -1] = True
    return TensorDict({
        K.ACTION_CHUNK_KEY: torch.randn(batch, H, D_F, generator=g, dtype=torch.float64),
        K.ACTION_IS_PAD_KEY: action_pad,
        K.FUTURE_LATENT_KEY: torch.randn(batch, V, R, C_Z, generator=g, dtype=torch.float64),
    }, batch_size=[batch])


def test_flow_matching_reduction_and_mask_by_hand():
    data = _fm_data()
    data[MASK] = torch.tensor([True, False, True, True])
    x, latent = data[K.ACTION_CHUNK_KEY], data[K.FUTURE_LATENT_KEY]
    valid = (~data[K.ACTION_IS_PAD_KEY] & data[MASK][:, None])[..., None].expand_as(x)
    frames = data[MASK][:, None, None, None].expand_as(latent)
    action_error = torch.where(valid, x**2, 0.0)
    video_error = torch.where(frames, latent**2, 0.0)
    per_sample = [error.flatten(1).sum(1) / kept.flatten(1).sum(1).clamp_min(1)
                  for error, kept in ((action_error, valid), (video_error, frames))]
    expected = {
        "mean": (action_error.sum() / valid.sum(), video_error.sum() / frames.sum()),
        "sum": (per_sample[0].sum(), per_sample[1].sum()),
        "none": tuple(per_sample),  # [B], 0 for the masked sample
    }
    for reduction, (action, video) in expected.items():
        out = _offset_loss(reduction=reduction)(data.clone())
        torch.testing.assert_close(out["loss_action_fm"], action)
        torch.testing.assert_close(out["loss_video_fm"], video)
        torch.testing.assert_close(out["action_fm_mse"], expected["mean"][0])  # metrics stay means


def test_flow_matching_masked_batch_equals_the_unmasked_sub_batch():
    data = _fm_data()
    data[MASK] = torch.tensor([True, False, True, True])
    garbage = data.clone()
    garbage[K.ACTION_CHUNK_KEY][1] = garbage[K.FUTURE_LATENT_KEY][1] = float("nan")
    sub_batch = data[data[MASK]].exclude(MASK)
    for reduction in ("mean", "sum"):
        loss = _offset_loss(reduction=reduction)
        masked, poisoned, sub = loss(data.clone()), loss(garbage), loss(sub_batch)
        for name in ("loss_action_fm", "loss_video_fm"):
            torch.testing.assert_close(masked[name], sub[name])
            torch.testing.assert_close(poisoned[name], sub[name])  # a masked sample's NaNs reach nothing


def test_loss_mask_key_none_and_a_bad_mask():
    data = _fm_data()
    data[MASK] = torch.tensor([True, False, True, True])
    loss = _offset_loss(reduction="sum")
    kept = loss(data.clone())["loss_action_fm"]
    loss.loss_mask_key = None
    assert loss(data.clone())["loss_action_fm"] > kept
    data[MASK] = torch.ones(4, H, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"loss mask \('collector', 'mask'\) must be bool \[\*B\]"):
        _offset_loss()(data)


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_flow_matching_batch_shapes_equal_the_flattened_batch(reduction):
    loss = _offset_loss(reduction=reduction)
    data = _fm_data(6)
    flat = loss(data.clone())
    grid = data.reshape(2, 3)
    out = loss(grid)
    for name in ("loss_action_fm", "loss_video_fm"):
        value = out[name].reshape(flat[name].shape) if reduction == "none" else out[name]
        torch.testing.assert_close(value, flat[name])
    assert grid[K.NOISY_ACTION_KEY].shape == (2, 3, H, D_F)  # the side effect keeps the input's shape
    if reduction == "none":
        assert out["loss_action_fm"].shape == (2, 3)
    single = loss(data[1].clone())
    torch.testing.assert_close(single["loss_action_fm"].reshape(-1), loss(data[1:2].clone())["loss_action_fm"].reshape(-1))


# -- the motion-aware transition loss, hand-computed with a fixed interval ---------------------------
class _Predictor(nn.Module):
    def __init__(self):
        super().__init__()
        self.proj = nn.Linear(4, 5)

    def forward(self, h, u, u_valid):
        return h + self.proj(u.mean(1)).unsqueeze(1)


def _mt_data(batch: int = 3) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict({K.TRANSITION_FEATURES_KEY: torch.randn(batch, 3, 2, 5, generator=g),  # V=2, B_z=2
                       K.ACTION_HIDDEN_KEY: torch.randn(batch, 4, 4, generator=g)}, batch_size=[batch])  # H=4


def test_transition_reduction_mask_and_batch_shapes_by_hand():
    predictor = _Predictor()
    data = _mt_data()
    features, hidden = data[K.TRANSITION_FEATURES_KEY], data[K.ACTION_HIDDEN_KEY]
    with torch.no_grad():  # interval (r, Delta) = (0, 1): frames 0 -> 1, actions 0..k-1 with k = 2
        per_sample = (predictor(features[:, 0], hidden[:, :2], None) - (features[:, 1] - features[:, 0])).pow(2).mean((-2, -1))
    data[MASK] = torch.tensor([True, False, True])
    kept = per_sample * torch.tensor([1.0, 0.0, 1.0])
    expected = {"mean": kept.sum() / 2, "sum": kept.sum(), "none": kept}
    for reduction, value in expected.items():
        loss = MotionAwareTransitionLoss(predictor, weight=0.5, interval_sampler=FixedWindowSampler(start=0, span=1),
                                         reduction=reduction)
        torch.testing.assert_close(loss(data)["loss_transition"].detach(), 0.5 * value)
        grid = _mt_data(6).reshape(2, 3)
        out = loss(grid)["loss_transition"]
        flat = loss(_mt_data(6))["loss_transition"]
        torch.testing.assert_close(out.reshape(flat.shape), flat)
        assert out.shape == ((2, 3) if reduction == "none" else ())
        single = loss(_mt_data(1)[0])["loss_transition"]
        torch.testing.assert_close(single.reshape(-1), loss(_mt_data(1))["loss_transition"].reshape(-1))


# -- the real model: the full objective on [2, 3] and [] batches ---------------------------------------
def test_full_objective_on_multi_dim_and_empty_batches():
    loss = make_aed_loss(_make_model(), LossConfig())
    batch = _make_batch(6)
    torch.manual_seed(0)
    flat = loss(batch.clone())
    torch.manual_seed(0)
    grid = loss(batch.clone().reshape(2, 3))
    torch.manual_seed(0)
    first = loss(batch[:1].clone())
    torch.manual_seed(0)
    single = loss(batch[0].clone())
    for name in loss.out_keys:
        torch.testing.assert_close(grid[name], flat[name])
        torch.testing.assert_close(single[name], first[name])


def test_full_objective_honours_the_collector_mask():
    loss = make_aed_loss(_make_model(), LossConfig(), reduction="sum")
    batch = _make_batch(3)
    batch[MASK] = torch.tensor([True, True, False])
    batch[K.ACTION_CHUNK_KEY][2] = float("nan")  # dropped: must not reach any loss
    batch[K.TRANSITION_FEATURES_KEY][2] = float("nan")
    out = loss(batch)
    assert all(out[name].isfinite() for name in ("loss_action_fm", "loss_video_fm", "loss_transition"))


# -- reset_parameters_recursive, reduction and select_out_keys on every loss ---------------------------
def _flat_observation() -> FlatObservation:
    return FlatObservation(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=4)


def _build(name: str, reduction: str = "mean"):
    if name in ("aed", "flow_matching", "transition"):
        model = _make_model()
        loss = make_aed_loss(model, LossConfig())
        return {"aed": loss, "flow_matching": loss.flow_matching, "transition": loss.transition}[name]
    flat = _flat_observation()
    if name == "act":
        return make_act_loss(make_act_actor(observation_dim=flat.dim, action_dim=4, horizon=8, model_dim=32,
                                            heads=2, layers=1), flat, reduction=reduction)
    return make_diffusion_loss(make_diffusion_actor(observation=flat, num_steps=5, action_dim=4, state_dim=5,
                                                    latent_channels=8, latent_tokens=6, text_dim=4, model_dim=32,
                                                    layers=1, heads=2, head_dim=16, horizon=8), flat,
                               reduction=reduction)


@pytest.mark.parametrize("name", ["aed", "flow_matching", "transition", "act", "diffusion"])
def test_reset_parameters_recursive_redraws_every_learned_tensor(name):
    loss = _build(name)
    params = dict(loss.named_parameters())
    with torch.no_grad():
        for param in params.values():
            param += 1000  # as TorchRL's reset_parameters_recursive_test
    shifted = {key: param.detach().clone() for key, param in params.items()}
    loss.reset_parameters_recursive()
    untouched = [key for key, param in params.items() if (param == shifted[key]).any()]
    assert not untouched, f"{len(untouched)} of {len(params)} tensors kept a shifted value: {untouched[:5]}"


def _baseline_batch(batch: int = 6) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict({K.CURRENT_LATENT_KEY: torch.randn(batch, 6, 8, generator=g),
                       K.STATE_KEY: torch.randn(batch, 5, generator=g),
                       K.INSTRUCTION_EMBEDDING_KEY: torch.randn(batch, 3, 4, generator=g),
                       K.ACTION_CHUNK_KEY: torch.randn(batch, 8, 4, generator=g)}, [batch])


@pytest.mark.parametrize("name, loss_key", [("act", "loss_act"), ("diffusion", "loss_diffusion_bc")])
def test_baselines_mask_batch_shapes_and_reduction(name, loss_key):
    loss = _build(name)
    data = _baseline_batch()
    data[MASK] = torch.tensor([True, False, True, True, False, True])
    torch.manual_seed(0)
    masked = loss(data)[loss_key]
    torch.manual_seed(0)
    torch.testing.assert_close(masked, loss(data[data[MASK]].exclude(MASK))[loss_key])  # the kept sub-batch
    data = data.exclude(MASK)
    torch.manual_seed(0)
    flat = loss(data)[loss_key]
    torch.manual_seed(0)
    torch.testing.assert_close(loss(data.reshape(2, 3))[loss_key], flat)
    torch.manual_seed(0)
    first = loss(data[:1])[loss_key]
    torch.manual_seed(0)
    torch.testing.assert_close(loss(data[0])[loss_key], first)
    torch.manual_seed(0)
    assert _build(name, reduction="none")(data.reshape(2, 3))[loss_key].shape[:2] == (2, 3)


def test_act_reduction_argument_reaches_torchrl():
    flat = _flat_observation()
    actor = make_act_actor(observation_dim=flat.dim, action_dim=4, horizon=8, model_dim=32, heads=2, layers=1)
    data = _baseline_batch()
    data[MASK] = torch.tensor([True, False, True, True, False, True])
    losses = {reduction: make_act_loss(actor, flat, reduction=reduction) for reduction in ("none", "mean", "sum")}
    torch.manual_seed(0)
    none = losses["none"](data)["loss_act"]
    assert none.shape == (6,) and (none[~data[MASK]] == 0).all()
    for reduction, expected in (("mean", none.sum() / 4), ("sum", none.sum())):
        torch.manual_seed(0)
        torch.testing.assert_close(losses[reduction](data)["loss_act"], expected)
    with pytest.raises(ValueError, match="reduction must be one of"):
        FlowMatchingLoss(_offset_loss().world_model, reduction="avg")


def test_select_out_keys_and_reset_out_keys():
    loss = make_aed_loss(_make_model(), LossConfig())
    everything = list(loss.out_keys)
    loss.select_out_keys("loss_action_fm", "loss_transition")
    assert sorted(loss(_make_batch()).keys()) == ["loss_action_fm", "loss_transition"]
    loss.reset_out_keys()
    assert loss.out_keys == everything and set(everything) <= set(loss(_make_batch()).keys())
    fm = _offset_loss().select_out_keys("loss_video_fm")
    assert list(fm(_fm_data()).keys()) == ["loss_video_fm"]
    act = _build("act").select_out_keys("loss_act")
    assert list(act(_baseline_batch()).keys()) == ["loss_act"]


def test_aed_loss_reductions_must_agree_and_total_loss_refuses_unreduced():
    model = _make_model()
    flow_matching = FlowMatchingLoss(model, reduction="sum")
    with pytest.raises(ValueError, match="reductions differ"):
        AEDLoss(flow_matching, MotionAwareTransitionLoss(model.transition_predictor))
    out = make_aed_loss(model, LossConfig(), reduction="none")(_make_batch())
    assert out["loss_transition"].shape == (3,)
    with pytest.raises(ValueError, match="expected a scalar"):
        total_loss(out)


def test_aed_loss_mask_key_reaches_both_losses():
    loss = make_aed_loss(_make_model(), LossConfig())
    loss.loss_mask_key = ("my", "valid")
    assert loss.flow_matching.loss_mask_key == loss.transition.loss_mask_key == ("my", "valid")
