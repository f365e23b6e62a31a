import pytest
import torch
from tensordict import TensorDict

from aed_rl.keys import AGGREGATED_ACTION_KEY, HISTORY_ACTION_KEY
from aed_rl.modules import AggregationMode, HistoryActionAggregator, aggregate_history


def _history():
    # 8 steps of (x, y, gripper); V=2 intervals of k=4.
    return torch.tensor([
        [1.0, 0.5, -1.0], [2.0, 0.5, -1.0], [3.0, 0.5, 1.0], [4.0, 0.5, 1.0],
        [-1.0, 0.0, 1.0], [-1.0, 1.0, 1.0], [-1.0, 2.0, -1.0], [-1.0, 3.0, -1.0],
    ])


class TestAggregateHistory:
    def test_hand_computed(self):
        out = aggregate_history(_history(), [True, True, False], intervals=2)
        # arm dims summed over each interval, gripper = the interval's last command
        expected = torch.tensor([[10.0, 2.0, 1.0], [-4.0, 6.0, -1.0]])
        torch.testing.assert_close(out, expected)

    def test_gripper_keeps_last_command_not_the_majority(self):
        h = torch.zeros(4, 2)
        h[:, 1] = torch.tensor([1.0, 1.0, 1.0, -1.0])
        assert aggregate_history(h, [True, False], intervals=1)[0, 1] == -1.0

    def test_batched_matches_per_sample_and_paper_shapes(self):
        h = torch.randn(3, 5, 32, 7)
        mask = [True] * 6 + [False]
        out = aggregate_history(h, mask, intervals=8)
        assert out.shape == (3, 5, 8, 7)
        torch.testing.assert_close(out[1, 2], aggregate_history(h[1, 2], mask, intervals=8))
        # sum over intervals of arm endpoints = total displacement
        torch.testing.assert_close(out[..., :6].sum(-2), h[..., :6].sum(-2))
        torch.testing.assert_close(out[..., 6], h[..., 3::4, 6])

    @pytest.mark.parametrize(
        "actions, mask, intervals, match",
        [
            (torch.zeros(30, 4), [True, True, True, False], 8, "divisible"),
            (torch.zeros(32, 4), [True, True, False], 8, r"arm_mask must have shape \(4,\)"),
            (torch.full((32, 4), float("nan")), [True] * 4, 8, "non-finite"),
            (torch.zeros(32), [True], 8, r"\[\.\.\., H_h, d_f\]"),
        ],
    )
    def test_bad_input(self, actions, mask, intervals, match):
        with pytest.raises(ValueError, match=match):
            aggregate_history(actions, mask, intervals)

    def test_integer_actions_rejected(self):
        with pytest.raises(TypeError, match="float tensor"):
            aggregate_history(torch.zeros(8, 2, dtype=torch.long), [True, False], 2)


class TestHistoryActionAggregator:
    @pytest.mark.parametrize("intervals", [0, -2, 1.5, True])
    def test_intervals_must_be_a_positive_int(self, intervals):
        with pytest.raises(ValueError, match=rf"HistoryActionAggregator: intervals must be a positive int, got {intervals!r}"):
            HistoryActionAggregator([True, False], intervals)

    def test_module_matches_function_and_keys_are_configurable(self):
        h = torch.randn(4, 8, 3)
        agg = HistoryActionAggregator([True, True, False], intervals=2, in_key="past", out_key=("x", "y"))
        td = agg(TensorDict({"past": h}, batch_size=[4]))
        torch.testing.assert_close(td["x", "y"], aggregate_history(h, [True, True, False], 2))
        assert agg.in_keys == ["past"] and agg.out_keys == [("x", "y")]

    def test_tok_agg_writes_interval_chunks(self):
        h = torch.randn(4, 8, 3)
        agg = HistoryActionAggregator([True, True, False], intervals=2, mode="tok_agg")
        out = agg(TensorDict({HISTORY_ACTION_KEY: h}, batch_size=[4]))[AGGREGATED_ACTION_KEY]
        assert out.shape == (4, 2, 4, 3)
        torch.testing.assert_close(out[:, 1, 2], h[:, 6])

    def test_mlp_mode_aggregates_like_the_paper(self):
        h = torch.randn(2, 8, 3)
        agg = HistoryActionAggregator([True, True, False], intervals=2, mode=AggregationMode.MLP)
        out = agg(TensorDict({HISTORY_ACTION_KEY: h}, batch_size=[2]))[AGGREGATED_ACTION_KEY]
        torch.testing.assert_close(out, aggregate_history(h, [True, True, False], 2))

    def test_missing_key_and_unknown_mode(self):
        agg = HistoryActionAggregator([True], intervals=1)
        with pytest.raises(KeyError, match="history"):
            agg(TensorDict({}, batch_size=[]))
        with pytest.raises(ValueError, match="unknown aggregation mode"):
            HistoryActionAggregator([True], intervals=1, mode="sum")
