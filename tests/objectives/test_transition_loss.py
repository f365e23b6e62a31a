"""MotionAwareTransitionLoss: gathering, masking, gradients and Theorem 1 (paper Sec. 3.2)."""
from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from aed_rl import keys
from aed_rl.objectives import (
    CurrentFrameStartSpanSampler,
    IntervalSampler,
    MotionAwareTransitionLoss,
    NoIntervalSampler,
    StartSpanSampler,
    interval_distribution,
)

V, K, B_Z, D_Z, D_A = 5, 2, 3, 4, 6
H = V * K


class _LinearPredictor(nn.Module):
    """A random predictor ``G(h, u, u_valid) = h A + (sum of valid u) W``."""

    def __init__(self, seed: int = 0, dtype=torch.float64):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.A = nn.Parameter(torch.randn(D_Z, D_Z, generator=g, dtype=dtype) / 2)
        self.W = nn.Parameter(torch.randn(D_A, B_Z * D_Z, generator=g, dtype=dtype) / 4)

    def forward(self, h, u, u_valid):
        pooled = (u * u_valid.unsqueeze(-1)).sum(1)
        return h @ self.A + (pooled @ self.W).view(-1, B_Z, D_Z)


class _Recorder(nn.Module):
    """Records what ``G`` receives; predicts no change."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.zeros(()))
        self.calls = []

    def forward(self, h, u, u_valid):
        self.calls.append((h.detach().clone(), u.detach().clone(), u_valid.clone()))
        return h * self.scale


class _FixedUniforms(IntervalSampler):
    """Feeds one fixed pair of uniforms to ``base`` for every sample (exact expectations)."""

    def __init__(self, base: IntervalSampler, u_first: float, u_second: float):
        self.base, self.u = base, (u_first, u_second)

    def from_uniform(self, u_first, u_second, num_frames):
        return self.base.from_uniform(torch.full_like(u_first, self.u[0]), torch.full_like(u_second, self.u[1]),
                                      num_frames)

    def distribution(self, intervals):
        return self.base.distribution(intervals)


def _make_data(batch: int = 3, seed: int = 0, intervals: int = V, dtype=torch.float64) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.TRANSITION_FEATURES_KEY: torch.randn(batch, intervals + 1, B_Z, D_Z, generator=g, dtype=dtype),
            keys.ACTION_HIDDEN_KEY: torch.randn(batch, intervals * K, D_A, generator=g, dtype=dtype),
            keys.ACTION_IS_PAD_KEY: torch.zeros(batch, intervals * K, dtype=torch.bool),
            keys.FUTURE_IS_PAD_KEY: torch.zeros(batch, intervals, dtype=torch.bool),
        },
        batch_size=[batch],
    )


def _direct_interval_loss(predictor, data, b: int, r: int, d: int) -> torch.Tensor:
    """``||G(h_r, u) - (h_{r+d} - h_r)||^2 / (B_z d_z)`` for one sample, sliced by hand."""
    features, hidden = data[keys.TRANSITION_FEATURES_KEY][b], data[keys.ACTION_HIDDEN_KEY][b]
    u = hidden[r * K:(r + d) * K].unsqueeze(0)
    pred = predictor(features[r].unsqueeze(0), u, torch.ones(u.shape[:2], dtype=torch.bool))[0]
    return (pred - (features[r + d] - features[r])).pow(2).mean()


def _theorem_weight(a: int, intervals: int) -> float:
    """``p_{a:b} = 1 / ((V - 1)(t + V - a))`` from the proof of Theorem 1 (offsets from t)."""
    return 1.0 / ((intervals - 1) * (intervals - a))


class TestGathering:
    def test_start_features_target_and_action_tokens(self):
        data = _make_data()
        data[keys.ACTION_HIDDEN_KEY] = (
            torch.arange(H, dtype=torch.float64)[None, :, None] + 100 * torch.arange(3.0)[:, None, None]
        ).expand(3, H, D_A).clone()
        recorder = _Recorder()
        loss = MotionAwareTransitionLoss(recorder)
        start, span = torch.tensor([1, 2, 4]), torch.tensor([2, 1, 1])
        prediction, target, valid = loss.predict_change(data, start, span)
        assert valid.all()
        h, u, u_valid = recorder.calls[-1]
        features = data[keys.TRANSITION_FEATURES_KEY]
        torch.testing.assert_close(h, features[torch.arange(3), start])
        torch.testing.assert_close(target, features[torch.arange(3), start + span] - features[torch.arange(3), start])
        assert u.shape == (3, K * 2, D_A)  # padded to the longest span
        assert u_valid.tolist() == [[True] * 4, [True, True, False, False], [True, True, False, False]]
        for b in range(3):
            steps = u[b, u_valid[b], 0] - 100 * b
            expected = torch.arange(start[b] * K, (start[b] + span[b]) * K, dtype=torch.float64)
            torch.testing.assert_close(steps, expected)

    def test_padded_actions_are_masked_and_do_not_change_the_loss(self):
        data = _make_data()
        data[keys.ACTION_IS_PAD_KEY][:, 7:] = True  # last 3 of H=10 steps
        data[keys.ACTION_IS_PAD_KEY][2, :] = True  # sample 2: nothing to attend to
        start, span = torch.tensor([3, 3, 1]), torch.tensor([2, 2, 1])
        loss = MotionAwareTransitionLoss(_LinearPredictor())
        losses, valid = loss.sample_losses(data, start, span)
        assert valid.tolist() == [True, True, False]
        garbage = data.clone()
        garbage[keys.ACTION_HIDDEN_KEY][data[keys.ACTION_IS_PAD_KEY]] = 1e6
        torch.testing.assert_close(loss.sample_losses(garbage, start, span)[0], losses)
        unmasked = data.clone()
        unmasked[keys.ACTION_IS_PAD_KEY][:] = False
        unmasked[keys.ACTION_HIDDEN_KEY][data[keys.ACTION_IS_PAD_KEY]] = 1e6
        assert not torch.allclose(loss.sample_losses(unmasked, start, span)[0][:2], losses)

    def test_padded_frames_limit_the_intervals(self):
        data = _make_data(batch=4)
        data[keys.FUTURE_IS_PAD_KEY][1, 3:] = True  # 3 usable future frames
        data[keys.FUTURE_IS_PAD_KEY][2, 1] = True  # a hole: only frame t+k is usable
        data[keys.FUTURE_IS_PAD_KEY][3, :] = True
        loss = MotionAwareTransitionLoss(_LinearPredictor())
        assert loss.num_frames(data).tolist() == [5, 3, 1, 0]
        _, valid = loss.sample_losses(data, torch.tensor([1, 1, 1, 1]), torch.tensor([3, 3, 1, 1]))
        assert valid.tolist() == [True, False, False, False]
        big = data.expand(500, 4).clone().reshape(2000)
        torch.manual_seed(0)
        out = loss(big)
        assert out["transition_valid_fraction"].item() == pytest.approx(0.5)  # samples 2 and 3 never fit


class TestLossValue:
    @pytest.mark.parametrize("loss_type", ["mse", "normalized_mse"])
    def test_matches_the_formula(self, loss_type):
        data = _make_data()
        predictor = _LinearPredictor()
        loss = MotionAwareTransitionLoss(predictor, weight=0.25, loss_type=loss_type,
                                         interval_sampler=_FixedUniforms(StartSpanSampler(), 0.6, 0.3))
        out = loss(data)
        start, span = loss.interval_sampler.sample(loss.num_frames(data))
        prediction, target, _ = loss.predict_change(data, start, span)
        if loss_type == "normalized_mse":
            prediction, target = F.normalize(prediction, dim=-1), F.normalize(target, dim=-1)
        expected = (prediction - target).pow(2).sum((-2, -1)).mean() / (B_Z * D_Z)
        torch.testing.assert_close(out["transition_mse"], expected)
        torch.testing.assert_close(out["loss_transition"], 0.25 * expected)
        b, r, d = 0, int(start[0]), int(span[0])
        if loss_type == "mse":
            direct = _direct_interval_loss(predictor, data, b, r, d)
            torch.testing.assert_close(loss.sample_losses(data, start, span)[0][0], direct)

    def test_an_interval_from_the_current_frame_predicts_from_it(self):
        """The reference code's ``r = 0``: ``h_t`` is the current frame's features, ``u`` the first actions."""
        data, predictor = _make_data(), _LinearPredictor()
        for u_first, u_second, (r, d) in ((0.0, 0.0, (0, 1)), (0.0, 0.99, (0, V))):
            sampler = _FixedUniforms(CurrentFrameStartSpanSampler(), u_first, u_second)
            start, span = sampler.sample(torch.full((data.shape[0],), V))
            assert set(start.tolist()) == {r} and set(span.tolist()) == {d}
            loss = MotionAwareTransitionLoss(predictor, interval_sampler=sampler)
            per_sample = loss.sample_losses(data, start, span)[0]
            for b in range(data.shape[0]):
                torch.testing.assert_close(per_sample[b], _direct_interval_loss(predictor, data, b, r, d))

    def test_a_predictor_that_reads_positions_gets_each_actions_step_in_the_chunk(self):
        class PositionRecorder(_Recorder):
            reads_positions = True

            def forward(self, h, u, u_valid, positions):
                self.calls.append(positions.clone())
                return h * self.scale

        data, recorder = _make_data(), PositionRecorder()
        sampler = _FixedUniforms(StartSpanSampler(), 0.6, 0.3)
        loss = MotionAwareTransitionLoss(recorder, interval_sampler=sampler)
        start, span = sampler.sample(loss.num_frames(data))
        loss.predict_change(data, start, span)
        (positions,) = recorder.calls
        r, d = int(start[0]), int(span[0])
        assert positions[0, : d * K].tolist() == list(range(r * K, (r + d) * K))

    def test_the_reference_target_projection_takes_changes_of_the_normalised_projected_features(self):
        from aed_rl.objectives.transition import target_projection_matrix

        data, predictor = _make_data(), _LinearPredictor()
        sampler = _FixedUniforms(StartSpanSampler(), 0.6, 0.3)
        loss = MotionAwareTransitionLoss(predictor, interval_sampler=sampler, target_projection=True)
        start, span = sampler.sample(loss.num_frames(data))
        _, target, _ = loss.predict_change(data, start, span)
        features = data[keys.TRANSITION_FEATURES_KEY]
        q = target_projection_matrix(D_Z).to(features.dtype)
        torch.testing.assert_close(q @ q.T, torch.eye(D_Z, dtype=q.dtype), atol=1e-6, rtol=0)
        h = F.layer_norm(features @ q, (D_Z,))  # per token, no affine
        r, d = int(start[0]), int(span[0])
        torch.testing.assert_close(target[0], h[0, r + d] - h[0, r])
        assert torch.equal(target_projection_matrix(D_Z), target_projection_matrix(D_Z))  # fixed, run to run

    def test_none_sampler_is_zero_without_calling_the_predictor(self):
        recorder = _Recorder()
        out = MotionAwareTransitionLoss(recorder, interval_sampler=NoIntervalSampler())(_make_data())
        assert out["loss_transition"].item() == 0 and not recorder.calls


class TestGradients:
    def test_reach_predictor_and_hidden_states_not_features(self):
        data = _make_data()
        features = data[keys.TRANSITION_FEATURES_KEY].requires_grad_()
        hidden = data[keys.ACTION_HIDDEN_KEY].requires_grad_()
        data[keys.ACTION_IS_PAD_KEY][:, -1] = True
        predictor = _LinearPredictor()
        loss = MotionAwareTransitionLoss(predictor, interval_sampler=_FixedUniforms(StartSpanSampler(), 0.99, 0.99))
        loss(data)["loss_transition"].backward()
        assert features.grad is None
        assert predictor.A.grad.abs().sum() > 0 and predictor.W.grad.abs().sum() > 0
        # r = 4, Delta = 1: steps [8, 10) are used, and step 9 is padded
        used = hidden.grad.abs().sum(-1) > 0
        assert used[:, 8].all() and not used[:, 9].any() and not used[:, :8].any()


class TestTheorem1:
    def test_expected_sampled_loss_equals_weighted_risk_exactly(self):
        data = _make_data(batch=3)
        predictor = _LinearPredictor(seed=1)
        sampler = StartSpanSampler()
        loss = MotionAwareTransitionLoss(predictor)
        # expectation over the sampler: every cell of an exact uniform grid, through forward()
        n1, n2 = V - 1, math.lcm(*range(1, V))
        expectation = 0.0
        for i, j in itertools.product(range(n1), range(n2)):
            loss.interval_sampler = _FixedUniforms(sampler, (i + 0.5) / n1, (j + 0.5) / n2)
            expectation += loss(data)["transition_mse"].item() / (n1 * n2)
        # the risk of the theorem, with its own p_{a:b}, by hand
        risk = sum(
            _theorem_weight(r, V) * _direct_interval_loss(predictor, data, b, r, d).item()
            for b in range(3) for r in range(1, V) for d in range(1, V - r + 1)
        ) / 3
        assert expectation == pytest.approx(risk, rel=1e-12)

    def test_sampled_loss_is_unbiased_within_sampling_error(self):
        predictor = _LinearPredictor(seed=2)
        data = _make_data(batch=2)
        risk = sum(
            float(p) * _direct_interval_loss(predictor, data, b, r, d).item()
            for b in range(2) for (r, d), p in interval_distribution(StartSpanSampler(), V)[0].items()
        ) / 2
        loss = MotionAwareTransitionLoss(predictor)
        big = data.expand(10_000, 2).clone().reshape(20_000)
        torch.manual_seed(0)
        start, span = loss.interval_sampler.sample(loss.num_frames(big))
        losses, _ = loss.sample_losses(big, start, span)
        assert abs(losses.mean().item() - risk) < 4 * losses.std().item() / losses.numel() ** 0.5

    @pytest.mark.parametrize("seed", range(5))
    def test_composition_bound_on_random_predictors(self, seed):
        intervals = 6
        data = _make_data(batch=16, seed=seed, intervals=intervals)
        loss = MotionAwareTransitionLoss(_LinearPredictor(seed=seed))
        joint, _ = interval_distribution(loss.interval_sampler, intervals)
        batch = torch.ones(16, dtype=torch.long)
        predictions, risk = {}, torch.zeros(16, dtype=torch.float64)
        for (r, d), p in joint.items():
            prediction, target, valid = loss.predict_change(data, r * batch, d * batch)
            losses, _ = loss.sample_losses(data, r * batch, d * batch)
            assert valid.all()
            torch.testing.assert_close(losses, (prediction - target).pow(2).sum((-2, -1)) / (B_Z * D_Z))
            predictions[(r, r + d)] = prediction
            risk += float(p) * losses
        composition = torch.zeros(16, dtype=torch.float64)
        for a, b, c in itertools.combinations(range(1, intervals + 1), 3):
            residual = predictions[(a, b)] + predictions[(b, c)] - predictions[(a, c)]
            error = residual.pow(2).sum((-2, -1)) / (B_Z * D_Z)
            kappa = 1 / joint[(a, b - a)] + 1 / joint[(b, c - b)] + 1 / joint[(a, c - a)]
            assert kappa == (intervals - 1) * (3 * intervals - 2 * a - b)  # the proof's closed form
            assert (error <= float(kappa) * risk * (1 + 1e-12)).all()
            composition = torch.maximum(composition, error)
        bound = (intervals - 1) * (3 * intervals - 4)
        assert (composition <= bound * risk).all()
        assert composition.mean() <= bound * risk.mean()
        assert composition.mean() > 0.01 * risk.mean()  # a real test: the predictors do not compose


class _LookupPredictor(nn.Module):
    """Reads the interval ``(a, b)`` off ``u`` (whose channel 0 is the step index) and
    outputs the true change of the linear features ``h_f = f e`` plus a chosen residual."""

    def __init__(self, direction: torch.Tensor, residuals: dict[tuple[int, int], torch.Tensor]):
        super().__init__()
        self.direction, self.residuals = direction, residuals

    def forward(self, h, u, u_valid):
        a = (u[:, 0, 0] / K).round().long()
        b = a + u_valid.sum(-1) // K
        zero = torch.zeros_like(self.direction)
        return torch.stack([
            (int(b_) - int(a_)) * self.direction + self.residuals.get((int(a_), int(b_)), zero)
            for a_, b_ in zip(a, b)
        ])


def test_composition_bound_is_attained():
    """Equality case of the weighted Cauchy-Schwarz step: the constant (V-1)(3V-4) is exact.

    Residuals ``r_{1:2} = s / p_{1:2}``, ``r_{2:V} = s / p_{2:V}``, ``r_{1:V} = -s / p_{1:V}``
    (zero elsewhere) give ``C = (V-1)(3V-4) R`` — so this fails if the loss's
    normalisation, the sampler's ``p`` or the gathered interval is off by anything.
    """
    intervals = 6
    g = torch.Generator().manual_seed(0)
    direction = torch.randn(B_Z, D_Z, generator=g, dtype=torch.float64)
    s = torch.randn(B_Z, D_Z, generator=g, dtype=torch.float64)
    joint, _ = interval_distribution(StartSpanSampler(), intervals)
    p = {(a, a + d): float(q) for (a, d), q in joint.items()}
    residuals = {(1, 2): s / p[(1, 2)], (2, intervals): s / p[(2, intervals)], (1, intervals): -s / p[(1, intervals)]}
    data = _make_data(batch=1, intervals=intervals)
    data[keys.TRANSITION_FEATURES_KEY] = (torch.arange(intervals + 1.0, dtype=torch.float64)[:, None, None]
                                          * direction)[None]
    data[keys.ACTION_HIDDEN_KEY] = torch.arange(intervals * K, dtype=torch.float64)[None, :, None].expand(
        1, intervals * K, D_A).clone()
    loss = MotionAwareTransitionLoss(_LookupPredictor(direction, residuals))
    one = torch.ones(1, dtype=torch.long)
    risk, predictions = 0.0, {}
    for (a, b), q in p.items():
        losses, _ = loss.sample_losses(data, a * one, (b - a) * one)
        risk += q * losses.item()
        predictions[(a, b)] = loss.predict_change(data, a * one, (b - a) * one)[0][0]
    composition = max(
        (predictions[(a, b)] + predictions[(b, c)] - predictions[(a, c)]).pow(2).mean().item()
        for a, b, c in itertools.combinations(range(1, intervals + 1), 3)
    )
    assert composition / risk == pytest.approx((intervals - 1) * (3 * intervals - 4), rel=1e-9)


class TestKeysAndErrors:
    def test_set_keys_reroutes_reads(self):
        data = _make_data()
        data["features"] = data[keys.TRANSITION_FEATURES_KEY].clone()
        data["hidden"] = data[keys.ACTION_HIDDEN_KEY] * 2
        loss = MotionAwareTransitionLoss(_Recorder())
        start, span = torch.tensor([1, 1, 1]), torch.tensor([1, 1, 1])
        default = loss.sample_losses(data, start, span)[0]
        loss.set_keys(transition_features="features", action_hidden="hidden")
        assert loss.in_keys[:2] == ["features", "hidden"]
        data["features"] = data["features"] * 3
        torch.testing.assert_close(loss.sample_losses(data, start, span)[0], 9 * default)
        del data[keys.ACTION_HIDDEN_KEY]
        loss.sample_losses(data, start, span)  # the default key is no longer read

    def test_user_errors(self):
        with pytest.raises(ValueError, match="weight"):
            MotionAwareTransitionLoss(_Recorder(), weight=-0.1)
        with pytest.raises(ValueError, match="loss_type"):
            MotionAwareTransitionLoss(_Recorder(), loss_type="l1")
        with pytest.raises(TypeError, match="IntervalSampler"):
            MotionAwareTransitionLoss(_Recorder(), interval_sampler="start_span")
        data = _make_data()
        del data[keys.ACTION_HIDDEN_KEY]
        with pytest.raises(ValueError, match="FlowMatchingLoss"):
            MotionAwareTransitionLoss(_Recorder())(data)
        data = _make_data()
        data[keys.ACTION_HIDDEN_KEY] = data[keys.ACTION_HIDDEN_KEY][:, :-1]
        data[keys.ACTION_IS_PAD_KEY] = data[keys.ACTION_IS_PAD_KEY][:, :-1]
        with pytest.raises(ValueError, match="multiple of V"):
            MotionAwareTransitionLoss(_Recorder())(data)

        class Wrong(nn.Module):
            def forward(self, h, u, u_valid):
                return h[:, :1]

        with pytest.raises(ValueError, match="transition predictor returned"):
            MotionAwareTransitionLoss(Wrong())(_make_data())
