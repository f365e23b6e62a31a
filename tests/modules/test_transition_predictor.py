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


def test_the_reference_inputs_add_positions_and_project_the_actions_by_their_chunk_steps():
    """``positions=(B_z, H)``: ``x = embed(h) + p_feature[:B_z]`` and ``u' = P(u) + p_action[step]``, the step of
    each action in the chunk; the same actions at other steps give another prediction."""
    from aed_rl.modules import TransitionPredictor

    torch.manual_seed(0)
    g = TransitionPredictor(feature_dim=4, hidden_dim=8, heads=2, blocks=1, positions=(3, 6))
    h, u, valid = torch.randn(2, 3, 4), torch.randn(2, 2, 8), torch.ones(2, 2, dtype=torch.bool)
    steps = torch.tensor([[0, 1], [4, 5]])
    out = g(h, u, valid, steps)
    x = g.embed(h) + g.feature_positions
    context = g.action_projection(u) + g.action_positions[steps]
    expected = g.head(g.norm(g.blocks[0](x, context, key_valid=valid)))
    torch.testing.assert_close(out, expected)
    assert not torch.allclose(g(h, u, valid, torch.tensor([[1, 2], [3, 4]])), out)
    torch.testing.assert_close(g(h, u, valid), g(h, u, valid, torch.tensor([[0, 1], [0, 1]])))  # default 0 .. S-1
    with pytest.raises(ValueError, match="4 feature tokens and 2 actions; it has positions for 3 and 6"):
        g(torch.randn(2, 4, 4), u, valid)
    assert not TransitionPredictor(feature_dim=4, hidden_dim=8, heads=2).reads_positions
