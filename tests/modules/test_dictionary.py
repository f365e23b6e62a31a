import pytest
import torch

from aed_rl.modules import ActionExperienceDictionary, MLPActionEncoder


def _make_dictionary(n=16, dim=8, intervals=3):
    torch.manual_seed(0)
    return ActionExperienceDictionary(num_entries=n, dim=dim, intervals=intervals)


class TestActionExperienceDictionary:
    def test_gradient_reaches_exactly_the_retrieved_rows(self):
        aed = _make_dictionary()
        ids = torch.tensor([[[1, 5, 16, 16], [5, 7, 2, 16], [16, 16, 16, 16]]])
        mask = ids != 16
        ids[0, 0, 3] = 9  # a real id whose mask is False: must not be retrieved
        mask[0, 0, 3] = False
        aed(ids, mask).square().sum().backward()
        grad_rows = set(torch.nonzero(aed.table.weight.grad.abs().sum(-1)).flatten().tolist())
        assert grad_rows == {1, 2, 5, 7}
        assert aed.pad_id not in grad_rows

    def test_masked_mean_and_empty_interval(self):
        aed = _make_dictionary()
        ids = torch.tensor([[[3, 4, 16], [16, 16, 16], [6, 6, 6]]])
        mask = ids != 16
        f = aed(ids, mask)
        table = aed.table.weight
        expected = aed.proj((table[3] + table[4]) / 2) + aed.position[0]
        torch.testing.assert_close(f[0, 0], expected)
        # an interval with no valid id pools to zeros: f = proj(0) + p, never NaN
        torch.testing.assert_close(f[0, 1], aed.proj.bias + aed.position[1])
        assert torch.isfinite(f).all()

    def test_positions_order_intervals(self):
        aed = _make_dictionary()
        ids = torch.full((1, 3, 2), 4)
        f = aed(ids, torch.ones_like(ids, dtype=torch.bool))
        assert not torch.allclose(f[0, 0], f[0, 1])

    @pytest.mark.parametrize("bad", [-1, 17])
    def test_ids_out_of_range(self, bad):
        aed = _make_dictionary()
        ids = torch.zeros(1, 3, 2, dtype=torch.long)
        ids[0, 1, 1] = bad
        with pytest.raises(ValueError, match=r"token ids: values must lie in \[0, 16\]"):
            aed(ids, torch.ones_like(ids, dtype=torch.bool))

    def test_bad_shapes(self):
        aed = _make_dictionary()
        with pytest.raises(ValueError, match=r"token ids: expected shape \[1, 3, \*\]"):
            aed(torch.zeros(1, 4, 2, dtype=torch.long), torch.ones(1, 4, 2, dtype=torch.bool))
        with pytest.raises(ValueError, match="token mask"):
            aed(torch.zeros(1, 3, 2, dtype=torch.long), torch.ones(1, 3, 3, dtype=torch.bool))
        with pytest.raises(TypeError, match="integer"):
            aed(torch.zeros(1, 3, 2), torch.ones(1, 3, 2, dtype=torch.bool))

    @pytest.mark.parametrize("name, sizes", [("num_entries", (0, 8, 3)), ("num_entries", (-1, 8, 3)),
                                             ("dim", (16, 0, 3)), ("intervals", (16, 8, 2.5))])
    def test_bad_sizes(self, name, sizes):
        with pytest.raises(ValueError, match=rf"ActionExperienceDictionary: {name} must be a positive int"):
            ActionExperienceDictionary(*sizes)


class TestPerTokenProjection:
    """``projection="per_token"`` (the reference code's): every retrieved row through LN, Linear(d, 2d), GELU,
    Linear(2d, d), LN, then the masked mean plus ``p_j``; the PAD row and masked ids still get no gradient."""

    def _dictionary(self):
        torch.manual_seed(0)
        return ActionExperienceDictionary(num_entries=16, dim=8, intervals=3, projection="per_token")

    def test_each_row_is_projected_then_pooled(self):
        aed = self._dictionary()
        ids = torch.tensor([[[3, 4, 16], [16, 16, 16], [6, 6, 6]]])
        f = aed(ids, ids != 16)
        table = aed.table.weight
        norm_in, up, _, down, norm_out = aed.proj

        def project(row):
            h = torch.nn.functional.layer_norm(row, (8,), norm_in.weight, norm_in.bias, norm_in.eps)
            h = down(torch.nn.functional.gelu(up(h)))
            return torch.nn.functional.layer_norm(h, (8,), norm_out.weight, norm_out.bias, norm_out.eps)

        torch.testing.assert_close(f[0, 0], (project(table[3]) + project(table[4])) / 2 + aed.position[0])
        torch.testing.assert_close(f[0, 1], aed.position[1])  # nothing valid: the position alone
        torch.testing.assert_close(f[0, 2], project(table[6]) + aed.position[2])
        assert len(aed.proj) == 5 and up.out_features == 16 and down.in_features == 16

    def test_gradient_reaches_exactly_the_retrieved_rows(self):
        aed = self._dictionary()
        ids = torch.tensor([[[1, 5, 16, 9], [5, 7, 2, 16], [16, 16, 16, 16]]])
        mask = (ids != 16) & (ids != 9)  # 9: a real id the mask drops
        aed(ids, mask).square().sum().backward()
        assert set(torch.nonzero(aed.table.weight.grad.abs().sum(-1)).flatten().tolist()) == {1, 2, 5, 7}

    def test_an_unknown_projection_is_refused(self):
        with pytest.raises(ValueError, match="projection='mean'; expected one of"):
            ActionExperienceDictionary(16, 8, 3, projection="mean")


def test_mlp_encoder_matches_dictionary_interface():
    enc = MLPActionEncoder(action_dim=4, dim=8, intervals=3)
    assert enc(torch.randn(2, 3, 4)).shape == (2, 3, 8)
    with pytest.raises(ValueError, match=r"aggregated actions: expected shape \[2, 3, 4\]"):
        enc(torch.randn(2, 3, 5))


def test_dictionary_as_tensordict_module_with_tok_agg_ids():
    # Tok->Agg (App. H.2): each interval's k raw actions are tokenized jointly; same ids/mask shapes
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule, TensorDictSequential

    from aed_rl import keys as K
    from aed_rl.modules import ActionTokenizerModule, FASTActionTokenizer, HistoryActionAggregator

    torch.manual_seed(0)
    tok = FASTActionTokenizer.fit(torch.rand(300, 4, 4) * 2 - 1, vocab_size=128, max_tokens=24)
    aed = ActionExperienceDictionary(num_entries=tok.vocab_size, dim=8, intervals=4)
    pipeline = TensorDictSequential(
        HistoryActionAggregator([True, True, True, False], intervals=4, mode="tok_agg"),
        ActionTokenizerModule(tok),
        TensorDictModule(aed, in_keys=[K.TOKEN_IDS_KEY, K.TOKEN_MASK_KEY], out_keys=[K.ACTION_EMBEDDING_KEY]),
    )
    td = pipeline(TensorDict({K.HISTORY_ACTION_KEY: torch.rand(3, 16, 4) * 2 - 1}, batch_size=[3]))
    assert td[K.AGGREGATED_ACTION_KEY].shape == (3, 4, 4, 4)
    assert td[K.TOKEN_IDS_KEY].shape == (3, 4, 24)
    assert td[K.ACTION_EMBEDDING_KEY].shape == (3, 4, 8) and torch.isfinite(td[K.ACTION_EMBEDDING_KEY]).all()
