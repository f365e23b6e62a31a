from fractions import Fraction

import pytest
import torch
from tensordict import TensorDict

from aed_rl import keys
from aed_rl.analysis.checkpoint_windows import load_checkpoint_windows
from aed_rl.analysis.composition import composition_analysis, composition_errors, plot_composition, transition_status
from aed_rl.modules import TransitionPredictor
from aed_rl.objectives import MotionAwareTransitionLoss

V, K, B_Z, D = 4, 2, 3, 5  # intervals, actions per interval, feature tokens, d_z = d_a


class AdditivePredictor(torch.nn.Module):
    """``G = sum of the valid hidden states``, on every feature token: composes exactly, by construction."""

    def forward(self, h, u, u_valid):
        return (u * u_valid.unsqueeze(-1)).sum(1, keepdim=True).expand_as(h).contiguous()


def _make_windows(batch=2, hidden=1.0, pad_last_frame=False):
    """Features ``h_j = j`` (so ``Delta h_{a:c} = c - a``) and hidden states ``hidden / K`` per action."""
    features = torch.arange(V + 1.0).view(1, V + 1, 1, 1).expand(batch, V + 1, B_Z, D).clone()
    td = TensorDict({keys.TRANSITION_FEATURES_KEY: features,
                     keys.ACTION_HIDDEN_KEY: torch.full((batch, V * K, D), hidden / K)}, batch_size=[batch])
    if pad_last_frame:
        pad = torch.zeros(batch, V, dtype=torch.bool)
        pad[1, -1] = True
        td[keys.FUTURE_IS_PAD_KEY] = pad
    return td


class TestCompositionErrors:
    def test_hand_computed_with_an_additive_predictor(self):
        errors = composition_errors(MotionAwareTransitionLoss(AdditivePredictor()), _make_windows(hidden=2.0))
        assert errors.triples.tolist() == [[1, 2, 3], [1, 2, 4], [1, 3, 4], [2, 3, 4]]
        assert errors.valid.all()
        torch.testing.assert_close(errors.errors["composition"], torch.zeros(2, 4))  # sums compose exactly
        spans = torch.tensor([2.0, 3.0, 3.0, 2.0])  # c - a; prediction 2 (c - a) against truth c - a
        for metric in ("direct", "composed", "truth"):
            torch.testing.assert_close(errors.errors[metric], spans.pow(2).expand(2, 4))
        # l_bar = sum_{r, Delta} Delta^2 / ((V - 1)(V - r)) = 14/9 + 5/6 + 1/3
        torch.testing.assert_close(errors.weighted_loss(), torch.full((2,), float(Fraction(49, 18)),
                                                                      dtype=torch.float64))
        summary = errors.summary()
        assert summary["mean"]["direct"] == pytest.approx(6.5) and summary["by_span"]["3"]["truth"] == 9
        assert summary["theorem1"] == {"windows": 2, "constant": 24, "weighted_mt_loss_mean": pytest.approx(49 / 18),
                                       "max_composition_over_weighted_loss_mean": 0.0, "max_pointwise_ratio": 0.0,
                                       "holds": True}

    def test_exact_predictions_have_no_error(self):
        errors = composition_errors(MotionAwareTransitionLoss(AdditivePredictor()), _make_windows(hidden=1.0))
        for metric in ("composition", "direct", "composed"):
            assert errors.errors[metric].abs().max() < 1e-12

    def test_padded_frames_invalidate_the_triples_that_reach_them(self):
        errors = composition_errors(MotionAwareTransitionLoss(AdditivePredictor()),
                                    _make_windows(pad_last_frame=True))
        assert errors.valid.tolist() == [[True] * 4, [True, False, False, False]]  # only (1, 2, 3) avoids frame 4
        assert errors.summary()["triples"] == 5 and errors.summary()["theorem1"]["windows"] == 1

    def test_theorem1_bound_holds_for_an_arbitrary_predictor(self, tmp_path):
        torch.manual_seed(0)
        td = _make_windows(batch=6)
        td[keys.TRANSITION_FEATURES_KEY] = torch.randn(6, V + 1, B_Z, D)
        td[keys.ACTION_HIDDEN_KEY] = torch.randn(6, V * K, 8)
        errors = composition_errors(MotionAwareTransitionLoss(TransitionPredictor(feature_dim=D, hidden_dim=8,
                                                                                  heads=2, blocks=1)), td)
        ratios = errors.bound_ratios()
        assert ratios.shape == (6, 4) and (ratios <= 1).all() and (ratios > 0).all()
        assert errors.summary()["theorem1"]["holds"]
        assert plot_composition(errors, tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"


def test_on_a_trained_checkpoint_and_without_mt(runs):
    windows = load_checkpoint_windows(runs["full"])
    assert transition_status(windows) is None
    rows = windows.select_rows(4)
    errors = composition_analysis(windows, rows, batch_size=3)
    assert errors.valid.shape == (len(rows), 4) and errors.valid.any()
    again = composition_analysis(windows, rows, batch_size=3)  # seeded: the same noise and flow times
    assert torch.equal(again.errors["direct"], errors.errors["direct"])
    assert errors.summary()["theorem1"]["holds"]

    no_mt = load_checkpoint_windows(runs["-MT"])
    assert no_mt.model.transition_predictor is None
    with pytest.raises(ValueError, match="trained without the MT loss .*ablation '-MT'.* no transition predictor"):
        composition_analysis(no_mt, rows)
