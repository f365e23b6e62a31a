"""AEDLoss, total_loss, LossConfig / make_aed_loss and the compose_losses example."""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from aed_rl import keys
from aed_rl.objectives import (
    ABLATIONS,
    AEDLoss,
    FixedWindowSampler,
    FlowMatchingLoss,
    GaussianTimeWeight,
    LossConfig,
    MotionAwareTransitionLoss,
    ablation_loss_config,
    make_aed_loss,
    total_loss,
)

B, H, D_F, V, R, C_Z, B_Z, D_Z, D_A = 4, 8, 3, 4, 6, 5, 2, 6, 5
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "compose_losses.py"


class _Predictor(nn.Module):
    def __init__(self):
        super().__init__()
        self.proj = nn.Linear(D_A, D_Z)

    def forward(self, h, u, u_valid):
        w = u_valid.unsqueeze(-1).float()
        return h + self.proj((u * w).sum(1) / w.sum(1)).unsqueeze(1)


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.embed, self.head, self.video = nn.Linear(D_F, D_A), nn.Linear(D_A, D_F), nn.Linear(C_Z, C_Z)
        self.transition_predictor = _Predictor()
        self.calls = 0

    def forward(self, noisy_action, noisy_latent):
        self.calls += 1
        hidden = self.embed(noisy_action)
        return self.head(hidden), self.video(noisy_latent), hidden


def _make_model() -> tuple[_Net, TensorDictModule]:
    net = _Net()
    model = TensorDictModule(net, in_keys=[keys.NOISY_ACTION_KEY, keys.NOISY_LATENT_KEY],
                             out_keys=[keys.ACTION_VELOCITY_KEY, keys.VIDEO_VELOCITY_KEY, keys.ACTION_HIDDEN_KEY])
    return net, model


def _make_data() -> TensorDict:
    return TensorDict(
        {
            keys.ACTION_CHUNK_KEY: torch.randn(B, H, D_F),
            keys.ACTION_IS_PAD_KEY: torch.zeros(B, H, dtype=torch.bool),
            keys.FUTURE_LATENT_KEY: torch.randn(B, V, R, C_Z),
            keys.TRANSITION_FEATURES_KEY: torch.randn(B, V + 1, B_Z, D_Z),
        },
        batch_size=[B],
    )


class TestAEDLoss:
    def test_one_model_forward_and_mt_trains_the_model(self):
        net, model = _make_model()
        loss = AEDLoss(FlowMatchingLoss(model), MotionAwareTransitionLoss(net.transition_predictor))
        out = loss(_make_data())
        assert net.calls == 1
        assert set(out.keys()) >= {"loss_action_fm", "loss_video_fm", "loss_transition", "transition_mse"}
        out["loss_transition"].backward()  # MT alone reaches the layer that makes the hidden states
        assert net.embed.weight.grad.abs().sum() > 0
        assert net.transition_predictor.proj.weight.grad.abs().sum() > 0
        assert net.video.weight.grad is None

    def test_parameters_are_shared_not_copied(self):
        net, model = _make_model()
        loss = AEDLoss(FlowMatchingLoss(model), MotionAwareTransitionLoss(net.transition_predictor))
        assert {id(p) for p in loss.parameters()} == {id(p) for p in net.parameters()}
        before = net.embed.weight.detach().clone()
        optimiser = torch.optim.SGD(loss.parameters(), lr=0.1)
        total_loss(loss(_make_data())).backward()
        optimiser.step()
        assert not torch.equal(net.embed.weight, before)

    def test_total_loss_is_the_sum_of_loss_terms(self):
        net, model = _make_model()
        out = AEDLoss(FlowMatchingLoss(model), MotionAwareTransitionLoss(net.transition_predictor))(_make_data())
        expected = out["loss_action_fm"] + out["loss_video_fm"] + out["loss_transition"]
        torch.testing.assert_close(total_loss(out), expected)
        with pytest.raises(ValueError, match="loss_"):
            total_loss(TensorDict({"action_fm_mse": torch.tensor(1.0)}, []))

    def test_set_keys_forwards_and_in_keys(self):
        net, model = _make_model()
        loss = AEDLoss(FlowMatchingLoss(model), MotionAwareTransitionLoss(net.transition_predictor))
        assert keys.ACTION_HIDDEN_KEY not in loss.in_keys  # the model writes it
        assert keys.TRANSITION_FEATURES_KEY in loss.in_keys and keys.ACTION_CHUNK_KEY in loss.in_keys
        loss.set_keys(action_is_pad="pad")
        assert loss.flow_matching.tensor_keys.action_is_pad == "pad"
        assert loss.transition.tensor_keys.action_is_pad == "pad"
        with pytest.raises(ValueError, match="no sub-loss accepts"):
            loss.set_keys(reward="r")

    def test_without_mt(self):
        net, model = _make_model()
        out = AEDLoss(FlowMatchingLoss(model))(_make_data())
        assert "loss_transition" not in out.keys()
        with pytest.raises(TypeError, match="FlowMatchingLoss"):
            AEDLoss(MotionAwareTransitionLoss(net.transition_predictor))


class TestLossConfig:
    def test_defaults_are_the_papers(self):
        config = LossConfig()
        assert (config.action_weight, config.video_weight, config.transition_weight) == (1.0, 1.0, 0.01)
        assert config.tau_shift == 5.0 and config.interval_sampler == "start_span" and config.transition

    @pytest.mark.parametrize("changes, match", [
        ({"video_weight": -1.0}, "video_weight"),
        ({"transition_weight": float("nan")}, "transition_weight"),
        ({"tau_shift": 0.0}, "tau_shift"),
        ({"interval_sampler": "uniform"}, "interval_sampler"),
        ({"transition_weight": 0.0}, "interval_sampler='none'"),
        ({"transition_loss": "l1"}, "transition_loss"),
        ({"interval_sampler": "fixed", "fixed_span": 0}, "span"),
        ({"time_weight_width": 0.0}, "time_weight_width"),
    ])
    def test_validation(self, changes, match):
        with pytest.raises(ValueError, match=match):
            LossConfig(**changes)

    def test_ablations_turn_mt_off(self):
        assert ablation_loss_config("full").transition
        for name in ABLATIONS[1:]:
            assert not ablation_loss_config(name).transition
        with pytest.raises(ValueError, match="ablation"):
            ablation_loss_config("-FM")

    def test_make_aed_loss(self):
        net, model = _make_model()
        config = LossConfig(interval_sampler="fixed", fixed_start=2, fixed_span=1, transition_weight=0.5,
                            time_weighting=True, video=False, transition_loss="normalized_mse")
        loss = make_aed_loss(model, config)
        assert loss.transition.transition_predictor is net.transition_predictor
        assert isinstance(loss.transition.interval_sampler, FixedWindowSampler)
        assert (loss.transition.interval_sampler.start, loss.transition.interval_sampler.span) == (2, 1)
        assert loss.transition.weight == 0.5 and loss.transition.loss_type == "normalized_mse"
        assert isinstance(loss.flow_matching.time_weight, GaussianTimeWeight) and not loss.flow_matching.video
        assert loss(_make_data())["transition_span_mean"].item() == 1.0
        assert make_aed_loss(model, ablation_loss_config("-MT")).transition is None

    def test_make_aed_loss_needs_a_predictor_for_mt(self):
        class NoPredictor(nn.Module):
            def forward(self, noisy_action):
                return noisy_action

        model = TensorDictModule(NoPredictor(), in_keys=[keys.NOISY_ACTION_KEY], out_keys=[keys.ACTION_VELOCITY_KEY])
        with pytest.raises(TypeError, match="transition_predictor"):
            make_aed_loss(model, LossConfig())
        assert make_aed_loss(model, LossConfig(interval_sampler="none")).transition is None


def test_compose_losses_example_runs():
    spec = importlib.util.spec_from_file_location("compose_losses", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    out = example.main(steps=3)
    assert {"loss_action_fm", "loss_video_fm", "loss_transition"} <= set(out)
    assert all(math.isfinite(v) for v in out.values())
