import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from aed_rl.keys import AGGREGATED_ACTION_KEY, TOKEN_IDS_KEY, TOKEN_MASK_KEY
from aed_rl.modules import ActionTokenizerModule, FASTActionTokenizer
from aed_rl.modules.fast_tokenizer import _quantise


def _smooth_chunks(n, steps=8, dim=3, seed=0):
    """Low-frequency trajectories in [-1, 1]."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, steps)[None, :, None]
    freq = torch.rand(n, 1, dim, generator=g) * 1.5
    phase = torch.rand(n, 1, dim, generator=g) * 2 * math.pi
    return 0.9 * torch.sin(2 * math.pi * freq * t + phase)


def _endpoints(n, dim=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, dim, generator=g) * 2 - 1


@pytest.fixture(scope="module")
def chunk_tok():
    return FASTActionTokenizer.fit(_smooth_chunks(2000), vocab_size=256, max_tokens=32)


@pytest.fixture(scope="module")
def point_tok():
    return FASTActionTokenizer.fit(_endpoints(3000), vocab_size=128, max_tokens=8)


class TestRoundTrip:
    def test_chunk_error_bounded_by_quantisation_step(self, chunk_tok):
        x = _smooth_chunks(300, seed=1)
        inside = ((x >= torch.from_numpy(chunk_tok.low).float()) & (x <= torch.from_numpy(chunk_tok.high).float()))
        x = x[inside.flatten(1).all(1)]  # rows inside the fitted range (no clipping)
        ids, mask = chunk_tok.encode(x)
        decoded, ok = chunk_tok.decode(ids, mask)
        assert ok.all()
        # Each DCT coefficient is off by at most 0.5/scale; the orthonormal
        # inverse keeps the L2 norm, so per dimension the time series is off by
        # at most sqrt(T) * 0.5/scale in normalised units.
        half_range = torch.from_numpy((chunk_tok.high - chunk_tok.low) / 2).float()
        bound = math.sqrt(chunk_tok.time_steps) * 0.5 / chunk_tok.scale * half_range
        err = (decoded - x).pow(2).sum(1).sqrt()  # [n, D] L2 over time
        assert (err <= bound + 1e-5).all()
        assert err.max() > 0  # lossy: the test would notice a no-op codec

    def test_single_endpoints_shape_and_error(self, point_tok):
        x = _endpoints(100, seed=2) * 0.95
        ids, mask = point_tok.encode(x.reshape(10, 10, 4))
        assert ids.shape == mask.shape == (10, 10, point_tok.max_tokens)
        decoded, ok = point_tok.decode(ids, mask)
        assert decoded.shape == (10, 10, 4) and ok.shape == (10, 10) and ok.all()
        half_range = torch.from_numpy((point_tok.high - point_tok.low) / 2).float()
        assert ((decoded.reshape(-1, 4) - x).abs() <= 0.5 / point_tok.scale * half_range + 1e-5).all()

    def test_torch_and_numpy_inputs_agree(self, point_tok):
        x = _endpoints(50, seed=3)
        a, _ = point_tok.encode(x)
        b, _ = point_tok.encode(x.numpy())
        assert torch.equal(a, b)


class TestPaddingAndFailures:
    def test_pad_id_fills_masked_positions(self, point_tok):
        ids, mask = point_tok.encode(_endpoints(200, seed=4))
        assert point_tok.pad_id == point_tok.vocab_size
        assert (ids[~mask] == point_tok.pad_id).all() and (ids[mask] < point_tok.vocab_size).all()
        # mask is a prefix: real ids first, then PAD
        assert (mask[:, 1:] <= mask[:, :-1]).all()

    def test_decode_ignores_ids_under_a_false_mask(self, point_tok):
        ids, mask = point_tok.encode(_endpoints(20, seed=5))
        garbage = ids.clone()
        garbage[~mask] = 10**6
        a, ok_a = point_tok.decode(ids, mask)
        b, ok_b = point_tok.decode(garbage, mask)
        assert ok_a.all() and ok_b.all() and torch.equal(a, b)

    def test_corrupted_ids_are_flagged_not_zeroed(self, point_tok):
        ids, mask = point_tok.encode(_endpoints(4, seed=6))
        bad = ids.clone()
        bad[0, 0] = point_tok.vocab_size + 7          # unknown id
        bad_mask = mask.clone()
        bad_mask[1, mask[1].sum() - 1] = False        # drop a real id: too few coefficients
        bad_mask[2, mask[2].sum()] = True             # add PAD as a real id: unknown
        decoded, ok = point_tok.decode(bad, bad_mask)
        assert ok.tolist() == [False, False, False, True]
        assert torch.isnan(decoded[:3]).all() and torch.isfinite(decoded[3]).all()

    def test_truncation_warns_and_does_not_decode(self):
        tok = FASTActionTokenizer.fit(_smooth_chunks(500), vocab_size=64, max_tokens=3)
        x = _smooth_chunks(20, seed=7)
        with pytest.warns(UserWarning, match="max_tokens=3"):
            ids, mask = tok.encode(x)
        assert ids.shape[-1] == 3 and mask.all()
        _, ok = tok.decode(ids, mask)
        assert not ok.any()

    def test_out_of_range_inputs_are_clipped(self, point_tok):
        high = torch.from_numpy(point_tok.high).float()
        low = torch.from_numpy(point_tok.low).float()
        x = torch.stack([high + 5.0, low - 5.0])
        ids, mask = point_tok.encode(x)
        ids_edge, _ = point_tok.encode(torch.stack([high, low]))
        assert torch.equal(ids, ids_edge)
        decoded, ok = point_tok.decode(ids, mask)
        assert ok.all()
        torch.testing.assert_close(decoded, torch.stack([high, low]), atol=0.1, rtol=0)

    def test_coefficients_beyond_the_fitted_range_are_clipped(self):
        # Fitted on near-constant chunks: the high-frequency range is tiny.
        base = _smooth_chunks(400) * 0.05
        base[:, 0] = -1.0
        base[:, -1] = 1.0
        tok = FASTActionTokenizer.fit(base, vocab_size=256, max_tokens=32)
        wild = torch.tensor([1.0, -1.0] * 4)[None, :, None].expand(1, 8, 3) * 0.9
        raw = _quantise(wild.double().numpy(), tok.low, tok.high, tok.scale)
        assert raw.max() > tok.max_token  # the input really is out of the fitted range
        ids, mask = tok.encode(wild)
        decoded, ok = tok.decode(ids, mask)
        assert ok.all() and torch.isfinite(decoded).all()


class TestFitAndPersistence:
    def test_fit_is_deterministic(self):
        data = _endpoints(1000, seed=8)
        a = FASTActionTokenizer.fit(data, vocab_size=96)
        b = FASTActionTokenizer.fit(data.clone(), vocab_size=96)
        assert a.state_dict() == b.state_dict()

    def test_save_load_gives_identical_ids(self, chunk_tok, tmp_path):
        chunk_tok.save(tmp_path / "tok")
        loaded = FASTActionTokenizer.load(tmp_path / "tok")
        x = _smooth_chunks(100, seed=9)
        assert torch.equal(chunk_tok.encode(x)[0], loaded.encode(x)[0])
        assert loaded.vocab_size == chunk_tok.vocab_size and loaded.pad_id == chunk_tok.pad_id
        assert not list((tmp_path / "tok").glob(".*"))  # no temporary files left

    def test_state_dict_travels_in_a_weights_only_checkpoint(self, point_tok, tmp_path):
        torch.save({"tokenizer": point_tok.state_dict()}, tmp_path / "ckpt.pt")
        state = torch.load(tmp_path / "ckpt.pt", weights_only=True)["tokenizer"]
        x = _endpoints(30, seed=10)
        assert torch.equal(FASTActionTokenizer.from_state_dict(state).encode(x)[0], point_tok.encode(x)[0])

    def test_load_refuses_foreign_truncated_and_corrupted_directories(self, point_tok, tmp_path):
        with pytest.raises(FileNotFoundError, match="fast_tokenizer.json"):
            FASTActionTokenizer.load(tmp_path)
        point_tok.save(tmp_path / "ok")
        (tmp_path / "ok" / "bpe.json").unlink()  # interrupted save
        with pytest.raises(FileNotFoundError, match="bpe.json"):
            FASTActionTokenizer.load(tmp_path / "ok")
        point_tok.save(tmp_path / "foreign")
        (tmp_path / "foreign" / "fast_tokenizer.json").write_text(json.dumps({"format": "other"}))
        with pytest.raises(ValueError, match="not a saved FASTActionTokenizer"):
            FASTActionTokenizer.load(tmp_path / "foreign")
        point_tok.save(tmp_path / "broken")
        (tmp_path / "broken" / "bpe.json").write_text("{not json")
        with pytest.raises(ValueError, match=r"bpe\.json is not valid JSON"):
            FASTActionTokenizer.load(tmp_path / "broken")

    @pytest.mark.parametrize(
        "data, kwargs, match",
        [
            (torch.zeros(0, 4), {}, "N > 0"),
            (torch.full((10, 4), float("inf")), {}, "non-finite"),
            (_endpoints(100), {"vocab_size": 5}, "smaller than the"),
            (torch.zeros(2, 2, 2, 2), {}, r"\[N, D\] or \[N, T, D\]"),
        ],
    )
    def test_fit_bad_input(self, data, kwargs, match):
        with pytest.raises(ValueError, match=match):
            FASTActionTokenizer.fit(data, **kwargs)

    def test_an_empty_batch_encodes_to_empty_ids_and_decodes_back(self, point_tok, chunk_tok):
        for tok, actions in ((point_tok, torch.zeros(0, 4)), (chunk_tok, torch.zeros(2, 0, 8, 3))):
            ids, mask = tok.encode(actions)
            assert ids.shape == mask.shape == (*actions.shape[:-1 if tok is point_tok else -2], tok.max_tokens)
            assert not mask.any()
            decoded, ok = tok.decode(ids, mask)
            assert decoded.shape == actions.shape and ok.shape == actions.shape[:-1 if tok is point_tok else -2]

    def test_encode_bad_input(self, point_tok, chunk_tok):
        with pytest.raises(ValueError, match=r"trailing shape \(4,\)"):
            point_tok.encode(torch.zeros(3, 5))
        with pytest.raises(ValueError, match=r"\[\.\.\., T, D\]"):
            chunk_tok.encode(torch.zeros(3, 3))
        with pytest.raises(ValueError, match="non-finite"):
            point_tok.encode(torch.tensor([[0.0, float("nan"), 0.0, 0.0]]))
        with pytest.raises(ValueError, match="same shape"):
            point_tok.decode(torch.zeros(2, 8, dtype=torch.long), torch.zeros(2, 7, dtype=torch.bool))

    def test_constant_dimension_gets_a_floor_on_its_range(self):
        data = _endpoints(500)
        data[:, 2] = 0.3
        tok = FASTActionTokenizer.fit(data, vocab_size=128)
        decoded, ok = tok.decode(*tok.encode(data[:10]))
        assert ok.all()
        torch.testing.assert_close(decoded[:, 2], torch.full((10,), 0.3), atol=0.06, rtol=0)


def test_tokenizer_module_writes_ids_and_mask(point_tok):
    agg = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (2, 8, 4))).float()
    td = ActionTokenizerModule(point_tok)(TensorDict({AGGREGATED_ACTION_KEY: agg}, batch_size=[2]))
    ids, mask = point_tok.encode(agg)
    assert torch.equal(td[TOKEN_IDS_KEY], ids) and torch.equal(td[TOKEN_MASK_KEY], mask)
    with pytest.raises(TypeError, match="FASTActionTokenizer"):
        ActionTokenizerModule(object())
