import pytest
import torch

from aed_rl.modules import TransitionPredictor


def _make_predictor():
    torch.manual_seed(0)
    return TransitionPredictor(feature_dim=16, hidden_dim=32, heads=2, blocks=3)


def test_padded_action_states_are_ignored():
    g = _make_predictor()
    h, u = torch.randn(3, 5, 16), torch.randn(3, 8, 32)
    valid = torch.arange(8) < torch.tensor([[2], [8], [0]])  # the last row has no valid state
    out = g(h, u, valid)
    assert out.shape == (3, 5, 16) and torch.isfinite(out).all()
    bumped = u.clone()
    bumped[~valid] = torch.randn_like(bumped[~valid]) * 10
    torch.testing.assert_close(g(h, bumped, valid), out)


def test_bad_shapes():
    g = _make_predictor()
    with pytest.raises(ValueError, match=r"u: expected shape \[3, \*, 32\]"):
        g(torch.randn(3, 5, 16), torch.randn(3, 8, 31), torch.ones(3, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"u_valid: expected shape \[3, 8\]"):
        g(torch.randn(3, 5, 16), torch.randn(3, 8, 32), torch.ones(3, 7, dtype=torch.bool))
