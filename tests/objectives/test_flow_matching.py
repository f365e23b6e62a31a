"""FlowMatchingLoss: target, time schedule, masking, weights and key routing (paper Eq. 1)."""
from __future__ import annotations

import math

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from aed_rl import keys
from aed_rl.modules import shift_tau
from aed_rl.objectives import FlowMatchingLoss, GaussianTimeWeight, sample_flow_time

B, H, D_F, V, R, C_Z = 4, 8, 3, 2, 6, 5


def _make_data(batch: int = B, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.ACTION_CHUNK_KEY: torch.randn(batch, H, D_F, generator=g),
            keys.ACTION_IS_PAD_KEY: torch.zeros(batch, H, dtype=torch.bool),
            keys.FUTURE_LATENT_KEY: torch.randn(batch, V, R, C_Z, generator=g),
            keys.FUTURE_IS_PAD_KEY: torch.zeros(batch, V, dtype=torch.bool),
        },
        batch_size=[batch],
    )


class _Oracle(nn.Module):
    """Recovers ``eps - x = (x^tau - x) / tau`` from the clean target: the exact velocity."""

    def forward(self, action, noisy_action, action_tau, latent, noisy_latent, video_tau):
        action_velocity = (noisy_action - action) / action_tau[:, None, None]
        video_velocity = (noisy_latent - latent) / video_tau[:, None, None, None]
        return action_velocity, video_velocity


def _make_oracle_model(
    clean=(keys.ACTION_CHUNK_KEY, keys.FUTURE_LATENT_KEY),
    noisy=(keys.NOISY_ACTION_KEY, keys.ACTION_TAU_KEY, keys.NOISY_LATENT_KEY, keys.VIDEO_TAU_KEY),
    out=(keys.ACTION_VELOCITY_KEY, keys.VIDEO_VELOCITY_KEY),
) -> TensorDictModule:
    return TensorDictModule(_Oracle(), in_keys=[clean[0], noisy[0], noisy[1], clean[1], noisy[2], noisy[3]],
                            out_keys=list(out))


class _Zero(nn.Module):
    def forward(self, noisy_action, noisy_latent):
        return torch.zeros_like(noisy_action), torch.zeros_like(noisy_latent)


def _make_zero_model() -> TensorDictModule:
    return TensorDictModule(_Zero(), in_keys=[keys.NOISY_ACTION_KEY, keys.NOISY_LATENT_KEY],
                            out_keys=[keys.ACTION_VELOCITY_KEY, keys.VIDEO_VELOCITY_KEY])


def _expected_zero_model_loss(data: TensorDict, tau_key, noisy_key, clean_key, pad_key) -> torch.Tensor:
    """The loss of a zero-velocity model, ``mean ||eps - x||^2``, from the written inputs."""
    tau, noisy, clean = data[tau_key], data[noisy_key], data[clean_key]
    tau = tau.reshape(*tau.shape, *(1,) * (clean.ndim - 1))
    target = (noisy - clean) / tau  # = eps - x under x^tau = (1 - tau) x + tau eps
    valid = ~data[pad_key]
    return target.pow(2)[valid].mean()


class TestFlowMatchingLoss:
    def test_exact_velocity_has_zero_loss(self):
        out = FlowMatchingLoss(_make_oracle_model())(_make_data())
        assert out["loss_action_fm"].item() < 1e-9
        assert out["loss_video_fm"].item() < 1e-9

    def test_target_is_eps_minus_x(self):
        data = _make_data()
        out = FlowMatchingLoss(_make_zero_model())(data)
        for loss_key, tau, noisy, clean, pad in (
            ("loss_action_fm", keys.ACTION_TAU_KEY, keys.NOISY_ACTION_KEY, keys.ACTION_CHUNK_KEY, keys.ACTION_IS_PAD_KEY),
            ("loss_video_fm", keys.VIDEO_TAU_KEY, keys.NOISY_LATENT_KEY, keys.FUTURE_LATENT_KEY, keys.FUTURE_IS_PAD_KEY),
        ):
            expected = _expected_zero_model_loss(data, tau, noisy, clean, pad)
            torch.testing.assert_close(out[loss_key], expected)
        # eps ~ N(0, I) independent of x: E||eps - x||^2 per element = 1 + E[x^2] ~ 2
        big = _make_data(batch=512)
        assert 1.8 < FlowMatchingLoss(_make_zero_model())(big)["action_fm_mse"].item() < 2.2

    def test_tau_follows_the_shifted_schedule_per_sample_and_expert(self):
        data = _make_data(batch=20_000)
        torch.manual_seed(0)
        FlowMatchingLoss(_make_zero_model(), tau_shift=5.0)(data)
        s = 5.0
        shifted_cdf = lambda tau: tau / (s - (s - 1) * tau)  # inverse of tau = s u / (1 + (s - 1) u)
        for tau_key in (keys.ACTION_TAU_KEY, keys.VIDEO_TAU_KEY):
            assert stats.kstest(data[tau_key].numpy(), shifted_cdf).pvalue > 1e-3
            assert stats.kstest(data[tau_key].numpy(), "uniform").pvalue < 1e-6
        action_tau, video_tau = data[keys.ACTION_TAU_KEY], data[keys.VIDEO_TAU_KEY]
        assert abs(torch.corrcoef(torch.stack([action_tau, video_tau]))[0, 1].item()) < 0.05

    def test_shift_one_is_plain_uniform(self):
        data = _make_data(batch=20_000)
        FlowMatchingLoss(_make_zero_model(), tau_shift=1.0)(data)
        assert stats.kstest(data[keys.ACTION_TAU_KEY].numpy(), "uniform").pvalue > 1e-3
        torch.testing.assert_close(shift_tau(torch.tensor([0.0, 0.5, 1.0]), 5.0), torch.tensor([0.0, 5 / 6, 1.0]))

    @pytest.mark.parametrize("which", ["action", "video"])
    def test_padded_steps_do_not_change_the_loss(self, which):
        clean_key, pad_key = {
            "action": (keys.ACTION_CHUNK_KEY, keys.ACTION_IS_PAD_KEY),
            "video": (keys.FUTURE_LATENT_KEY, keys.FUTURE_IS_PAD_KEY),
        }[which]
        loss_key = f"loss_{which}_fm"
        loss = FlowMatchingLoss(_make_zero_model())
        data = _make_data()
        data[pad_key][:, -1] = True
        data[pad_key][0] = True  # a wholly padded sample too
        results = []
        for garbage in (0.0, 1e6, float("nan")):
            padded = data.clone()
            padded[clean_key][data[pad_key]] = garbage
            torch.manual_seed(0)
            results.append(loss(padded)[loss_key])
        torch.testing.assert_close(results[0], results[1])
        torch.testing.assert_close(results[0], results[2])
        unmasked = data.clone()
        del unmasked[pad_key]  # absent mask = nothing padded
        torch.manual_seed(0)
        assert not torch.isclose(loss(unmasked)[loss_key], results[0])

    def test_weights_and_time_weighting(self):
        data = _make_data()
        torch.manual_seed(0)
        plain = FlowMatchingLoss(_make_zero_model())(data.clone())
        torch.manual_seed(0)
        scaled = FlowMatchingLoss(_make_zero_model(), action_weight=0.5, video_weight=3.0)(data.clone())
        torch.testing.assert_close(scaled["loss_action_fm"], 0.5 * plain["loss_action_fm"])
        torch.testing.assert_close(scaled["loss_video_fm"], 3.0 * plain["loss_video_fm"])
        torch.testing.assert_close(scaled["action_fm_mse"], plain["action_fm_mse"])  # metric: unweighted

        weight = GaussianTimeWeight(center=0.3, width=0.1)
        weighted_data = data.clone()
        torch.manual_seed(0)
        weighted = FlowMatchingLoss(_make_zero_model(), time_weight=weight)(weighted_data)
        tau = weighted_data[keys.ACTION_TAU_KEY]
        target = (weighted_data[keys.NOISY_ACTION_KEY] - data[keys.ACTION_CHUNK_KEY]) / tau[:, None, None]
        expected = (weight(tau)[:, None, None] * target.pow(2)).mean()
        torch.testing.assert_close(weighted["loss_action_fm"], expected)

    def test_time_weight_has_mean_one_under_the_schedule(self):
        weight = GaussianTimeWeight(center=0.6, width=0.2, shift=5.0)
        tau = sample_flow_time((400_000,), shift=5.0, generator=torch.Generator().manual_seed(0))
        w = weight(tau)
        assert abs(w.mean().item() - 1) < 4 * w.std().item() / 400_000**0.5
        assert weight(torch.tensor(0.6)) > weight(torch.tensor(0.2))
        with pytest.raises(ValueError, match="width"):
            GaussianTimeWeight(width=0.0)
        with pytest.raises(ValueError, match="normalised for shift"):
            FlowMatchingLoss(_make_zero_model(), tau_shift=1.0, time_weight=weight)

    def test_the_reference_codes_weight_is_zero_at_both_ends_and_208_at_the_middle(self):
        """Fast-WAM's training weight: ``(exp(-2 (tau - 0.5)^2) - exp(-1/2)) / Z``, ``Z`` its mean under the
        shift-5 schedule; hand-computed at three times, and its share of the weighted loss above 0.9."""
        weight = GaussianTimeWeight(center=0.5, width=0.5, shift=5.0, subtract_minimum=True)
        u = (torch.arange(100_000, dtype=torch.float64) + 0.5) / 100_000
        tau = 5 * u / (1 + 4 * u)  # the schedule's quantiles
        z = (torch.exp(-2 * (tau - 0.5) ** 2) - math.exp(-0.5)).mean()
        for t in (0.0, 0.25, 0.5, 1.0):
            expected = (math.exp(-2 * (t - 0.5) ** 2) - math.exp(-0.5)) / z
            torch.testing.assert_close(weight(torch.tensor(t, dtype=torch.float64)), expected.double(), rtol=1e-6, atol=1e-9)
        assert abs(float(weight(torch.tensor(0.5))) - 2.076) < 1e-3
        w = weight(tau)
        assert abs(float(w.mean()) - 1) < 1e-6
        assert abs(float((tau > 0.9).double().mean()) - 0.3571) < 1e-3  # 35.7 % of the samples ...
        assert abs(float(w[tau > 0.9].sum() / w.sum()) - 0.1009) < 1e-3  # ... 10.1 % of the weighted loss
        plain = GaussianTimeWeight(center=0.5, width=0.5, shift=5.0)
        assert float(plain(torch.tensor(0.0))) > 0.7  # without the subtraction the ends keep most of their weight

    def test_action_only_skips_the_video_term(self):
        class ActionOnly(nn.Module):
            def forward(self, noisy_action):
                return torch.zeros_like(noisy_action)

        model = TensorDictModule(ActionOnly(), in_keys=[keys.NOISY_ACTION_KEY], out_keys=[keys.ACTION_VELOCITY_KEY])
        loss = FlowMatchingLoss(model, video=False)
        data = _make_data()
        out = loss(data)
        assert "loss_video_fm" not in out.keys() and "loss_video_fm" not in loss.out_keys
        assert keys.NOISY_LATENT_KEY not in data.keys(True)  # an action-only model gets no video inputs
        assert keys.FUTURE_LATENT_KEY not in loss.in_keys
        del data[keys.FUTURE_LATENT_KEY]
        loss(data)  # nor needs the clean video latents
        with pytest.raises(ValueError, match="video_velocity"):
            FlowMatchingLoss(model)(_make_data())

    def test_action_only_still_feeds_a_model_that_reads_the_video(self):
        class ReadsVideo(nn.Module):
            def forward(self, noisy_action, noisy_latent):
                return torch.zeros_like(noisy_action)

        model = TensorDictModule(ReadsVideo(), in_keys=[keys.NOISY_ACTION_KEY, keys.NOISY_LATENT_KEY],
                                 out_keys=[keys.ACTION_VELOCITY_KEY])
        data = _make_data()
        out = FlowMatchingLoss(model, video=False)(data)
        assert "loss_video_fm" not in out.keys() and keys.NOISY_LATENT_KEY in data.keys(True)

    def test_set_keys_reroutes_reads_and_writes(self):
        custom = {
            "action": "my_action", "latent": "my_latent", "action_is_pad": "my_pad",
            "noisy_action": "xa", "action_tau": "ta", "noisy_latent": "xv", "video_tau": "tv",
            "action_velocity": "va", "video_velocity": "vv",
        }
        model = _make_oracle_model(clean=("my_action", "my_latent"), noisy=("xa", "ta", "xv", "tv"), out=("va", "vv"))
        loss = FlowMatchingLoss(model)
        loss.set_keys(**custom)
        data = _make_data()
        data["my_action"] = torch.randn(B, H, D_F)
        data["my_latent"] = torch.randn(B, V, R, C_Z)
        data["my_pad"] = torch.zeros(B, H, dtype=torch.bool)
        data[keys.ACTION_CHUNK_KEY] = torch.full((B, H, D_F), float("nan"))  # must not be read
        out = loss(data)
        assert out["loss_action_fm"].item() < 1e-9 and out["loss_video_fm"].item() < 1e-9
        assert {"xa", "ta", "xv", "tv", "va", "vv"} <= set(data.keys())
        assert "my_action" in loss.in_keys and "xa" not in loss.in_keys
        loss.set_keys(action=None)  # back to the default key, which holds nan
        assert torch.isnan(loss(data)["loss_action_fm"])

    def test_outputs_stay_in_the_input_and_gradients_flow(self):
        net = nn.Linear(D_F, D_F)

        class Model(nn.Module):
            def forward(self, noisy_action, noisy_latent):
                hidden = net(noisy_action)
                return hidden, torch.zeros_like(noisy_latent), hidden

        model = TensorDictModule(Model(), in_keys=[keys.NOISY_ACTION_KEY, keys.NOISY_LATENT_KEY],
                                 out_keys=[keys.ACTION_VELOCITY_KEY, keys.VIDEO_VELOCITY_KEY, keys.ACTION_HIDDEN_KEY])
        data = _make_data()
        out = FlowMatchingLoss(model)(data)
        assert data[keys.ACTION_HIDDEN_KEY].grad_fn is not None  # left for the MT loss
        out["loss_action_fm"].backward()
        assert net.weight.grad is not None and net.weight.grad.abs().sum() > 0
        assert all(not k.startswith("loss_") or k in ("loss_action_fm", "loss_video_fm") for k in out.keys())

    def test_user_errors(self):
        with pytest.raises(ValueError, match="action_weight"):
            FlowMatchingLoss(_make_zero_model(), action_weight=-1.0)
        data = _make_data()
        del data[keys.FUTURE_LATENT_KEY]
        with pytest.raises(ValueError, match="latent"):
            FlowMatchingLoss(_make_zero_model())(data)
        data = _make_data()
        data[keys.ACTION_IS_PAD_KEY] = torch.zeros(B, H + 1, dtype=torch.bool)
        with pytest.raises(ValueError, match="is_pad"):
            FlowMatchingLoss(_make_zero_model())(data)

        class WrongShape(nn.Module):
            def forward(self, noisy_action, noisy_latent):
                return noisy_action[:, :-1], noisy_latent

        model = TensorDictModule(WrongShape(), in_keys=[keys.NOISY_ACTION_KEY, keys.NOISY_LATENT_KEY],
                                 out_keys=[keys.ACTION_VELOCITY_KEY, keys.VIDEO_VELOCITY_KEY])
        with pytest.raises(ValueError, match="action_velocity"):
            FlowMatchingLoss(model)(_make_data())
