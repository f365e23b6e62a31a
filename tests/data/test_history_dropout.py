"""HistoryDropout swaps whole windows' history for the empty one, at the asked rate, and refuses bad input."""
import pytest
import torch
from tensordict import TensorDict

from aed_rl import keys
from aed_rl.data import HistoryDropout

V, M = 3, 4


def _windows(n: int) -> TensorDict:
    ids = torch.arange(n * V * M).reshape(n, V, M) + 1  # no window holds the empty ids (0)
    return TensorDict({keys.TOKEN_IDS_KEY: ids, keys.TOKEN_MASK_KEY: torch.ones(n, V, M, dtype=torch.bool),
                       keys.STATE_KEY: torch.randn(n, 7)}, [n])


def _dropout(probability: float) -> HistoryDropout:
    empty = {keys.TOKEN_IDS_KEY: torch.zeros(V, M, dtype=torch.long),
             keys.TOKEN_MASK_KEY: torch.tensor([[True, False, False, False]] * V)}
    return HistoryDropout(empty, probability)


def test_probability_zero_and_one_keep_or_empty_every_window():
    td = _windows(5)
    kept = _dropout(0.0)(td.clone())
    assert (kept == td).all()
    emptied = _dropout(1.0)(td.clone())
    assert (emptied[keys.TOKEN_IDS_KEY] == 0).all()
    assert emptied[keys.TOKEN_MASK_KEY].sum().item() == 5 * V
    assert torch.equal(emptied[keys.STATE_KEY], td[keys.STATE_KEY])  # only the history changes


def test_each_window_is_dropped_whole_at_the_asked_rate():
    torch.manual_seed(0)
    td = _windows(4000)
    out = _dropout(0.3)(td.clone())
    ids_dropped = (out[keys.TOKEN_IDS_KEY] == 0).flatten(1)
    assert (ids_dropped.all(1) | ~ids_dropped.any(1)).all()  # never part of a window
    dropped = ids_dropped.all(1)
    assert torch.equal(dropped, out[keys.TOKEN_MASK_KEY].sum((1, 2)) == V)  # ids and mask go together
    assert torch.equal(out[keys.TOKEN_IDS_KEY][~dropped], td[keys.TOKEN_IDS_KEY][~dropped])
    assert abs(dropped.float().mean().item() - 0.3) < 0.03  # 4000 draws: sd 0.007


def test_the_draw_follows_the_global_seed():
    td = _windows(64)
    torch.manual_seed(3)
    first = _dropout(0.5)(td.clone())
    torch.manual_seed(3)
    assert (first == _dropout(0.5)(td.clone())).all()


def test_bad_input_is_refused_with_the_key_and_shapes():
    with pytest.raises(ValueError, match=r"probability must lie in \[0, 1\], got 1.5"):
        _dropout(1.5)
    with pytest.raises(ValueError, match="names no history key"):
        HistoryDropout({}, 0.5)
    td = _windows(2)
    td.set(keys.TOKEN_IDS_KEY, torch.ones(2, V, M + 1, dtype=torch.long))
    with pytest.raises(ValueError, match=r"token_ids.*per-window shape \(3, 5\); the empty history is \(3, 4\)"):
        _dropout(0.5)(td)
