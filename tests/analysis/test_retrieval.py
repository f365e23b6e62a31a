import pytest
import torch

from aed_rl.analysis.retrieval import group_coverage, plot_retrieval_heatmap, retrieval_frequency

PAD = 6  # N = 6 entries, PAD id 6


def _make_table():
    """Three windows (V=4 intervals, M=3 ids), tasks [0, 0, 1]; ``PAD`` and masked ids are not retrieved."""
    ids = torch.tensor([
        [[0, 1, PAD], [1, 1, PAD], [2, PAD, PAD], [0, 2, PAD]],  # groups {0, 1} and {0, 2}
        [[3, PAD, PAD], [3, PAD, PAD], [4, 0, PAD], [4, PAD, PAD]],  # groups {3} and {0, 4}
        [[0, 5, 5], [1, PAD, PAD], [5, PAD, PAD], [1, 0, PAD]],  # groups {0, 1, 5} and {0, 1, 5}
    ])
    mask = ids != PAD
    mask[2, 0, 2] = False  # a masked-out real id: the model's dictionary does not look it up
    return ids, mask, torch.tensor([0, 0, 1])


class TestGroupCoverage:
    def test_hand_computed(self):
        ids, mask, _ = _make_table()
        expected = torch.tensor([
            [1.0, 0.5, 0.5, 0.0, 0.0, 0.0],
            [0.5, 0.0, 0.0, 0.5, 0.5, 0.0],
            [1.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        ])
        torch.testing.assert_close(group_coverage(ids, mask, PAD), expected)

    def test_group_size_one_is_the_share_of_intervals_and_repeats_count_once(self):
        ids, mask, _ = _make_table()
        coverage = group_coverage(ids, mask, PAD, group_size=1)
        assert coverage[0].tolist() == [0.5, 0.5, 0.5, 0.0, 0.0, 0.0]  # id 1 twice in interval 1: once
        assert set(group_coverage(ids, mask, PAD, group_size=4).unique().tolist()) <= {0.0, 1.0}

    def test_bad_input_names_what_was_expected(self):
        ids, mask, _ = _make_table()
        with pytest.raises(ValueError, match="V=4 intervals do not split into groups of 3"):
            group_coverage(ids, mask, PAD, group_size=3)
        with pytest.raises(ValueError, match=r"valid ids must lie in \[0, 4\) \(PAD is 4\); got 0..5"):
            group_coverage(ids, mask, 4)
        with pytest.raises(ValueError, match="token mask: expected bool"):
            group_coverage(ids, mask.long(), PAD)


class TestRetrievalFrequency:
    def test_counts_coverage_share_and_sharing(self):
        ids, mask, tasks = _make_table()
        result = retrieval_frequency(ids, mask, tasks, ["a", "b"], PAD, chunk=2)  # chunks of 2 windows
        assert result.windows.tolist() == [2, 1]
        assert result.counts.tolist() == [[3, 3, 2, 2, 2, 0], [2, 2, 0, 0, 0, 2]]
        torch.testing.assert_close(result.coverage, torch.tensor([[0.75, 0.25, 0.25, 0.25, 0.25, 0.0],
                                                                  [1.0, 1.0, 0.0, 0.0, 0.0, 1.0]]))
        torch.testing.assert_close(result.share.sum(-1), torch.ones(2))
        # ids 0 and 1 are retrieved by both tasks (0 first: higher mean coverage), then by mean coverage
        assert result.shared_ids(4).tolist() == [0, 1, 5, 2]
        summary = result.summary(top=2)
        assert summary["ids_used_by_every_task"] == 2 and summary["ids_used"] == 6
        assert summary["most_shared"][0] == {"id": 0, "tasks": 2, "coverage_percent": {"a": 75.0, "b": 100.0},
                                             "share_percent": {"a": 25.0, "b": 33.33}}
        assert summary["tasks"]["b"] == {"windows": 1, "retrievals": 6, "distinct_ids": 3,
                                         "top_ids": {"0": 100.0, "1": 100.0}}

    def test_bad_task_ids(self):
        ids, mask, _ = _make_table()
        with pytest.raises(ValueError, match=r"task_ids: expected long \[3\] in \[0, 2\)"):
            retrieval_frequency(ids, mask, torch.tensor([0, 1, 2]), ["a", "b"], PAD)

    def test_heat_map_png(self, tmp_path):
        ids, mask, tasks = _make_table()
        path = plot_retrieval_heatmap(retrieval_frequency(ids, mask, tasks, ["a", "b"], PAD), tmp_path / "r.png", top=3)
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
