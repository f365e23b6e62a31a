import math

import pytest
import torch

from aed_rl.analysis.similarity import plot_skill_similarity, skill_similarity
from aed_rl.analysis.skills import SKILLS

REACH, GRASP, PUSH = SKILLS.index("reach"), SKILLS.index("grasp"), SKILLS.index("push")


def _make_samples():
    """Three tasks; reach points along x, push along y, with task-specific tilts (hand-checkable cosines)."""
    x = torch.tensor([
        [1.0, 0.0], [0.0, 1.0],            # task 0: reach, push
        [1.0, 0.0], [0.6, 0.8],            # task 1: reach, push
        [0.8, 0.6], [0.0, 2.0], [0.0, 1.0],  # task 2: reach, push, push (scale does not matter)
    ])
    return x, torch.tensor([REACH, PUSH, REACH, PUSH, REACH, PUSH, PUSH]), torch.tensor([0, 0, 1, 1, 2, 2, 2])


class TestSkillSimilarity:
    def test_hand_computed(self):
        result = skill_similarity(*_make_samples())
        assert result.skills == ["reach", "push"] and result.samples == 7
        # reach-reach cross-task cosines: (0,1) 1, (0,2) .8, (1,2) .8 -> mean .8667 over 3 unordered pairs
        # push-push: (0,1) .8, (0,2) 1, 1, (1,2) .8, .8 -> 4.4 / 5
        # reach-push: every (reach of one task, push of another task) pair
        pushes = {0: [[0.0, 1.0]], 1: [[0.6, 0.8]], 2: [[0.0, 1.0], [0.0, 1.0]]}
        reaches = {0: [1.0, 0.0], 1: [1.0, 0.0], 2: [0.8, 0.6]}
        cross = [sum(a * b for a, b in zip(reaches[t], p))
                 for t in reaches for s in pushes if s != t for p in pushes[s]]
        expected = [[(1 + 0.8 + 0.8) / 3, sum(cross) / len(cross)], [sum(cross) / len(cross), 4.4 / 5]]
        torch.testing.assert_close(result.matrix, torch.tensor(expected), rtol=1e-6, atol=1e-6)
        assert result.pairs.tolist() == [[6, len(cross)], [len(cross), 10]]  # same-skill pairs count both orders
        assert result.same == pytest.approx((2 * 2.6 + 2 * 4.4) / 16)
        assert result.different == pytest.approx(sum(cross) / len(cross))
        # per skill: medians over task pairs of the same-skill scores
        assert result.per_skill["reach"]["same_median"] == pytest.approx(0.8)
        assert result.per_skill["reach"]["task_pairs"] == 3

    def test_invariances_and_what_is_left_out(self):
        x, skills, tasks = _make_samples()
        base = skill_similarity(x, skills, tasks)
        rotation = torch.tensor([[0.6, -0.8], [0.8, 0.6]])
        rotated = skill_similarity(x @ rotation.T * 3.0, skills, tasks)
        torch.testing.assert_close(rotated.matrix, base.matrix)
        # samples of one task never pair with each other, and unlabelled samples are dropped
        more = skill_similarity(torch.cat([x, -x[:1]]), torch.cat([skills, torch.tensor([-1])]),
                                torch.cat([tasks, torch.tensor([0])]))
        torch.testing.assert_close(more.matrix, base.matrix)
        one_task = skill_similarity(x, skills, torch.zeros(7, dtype=torch.long))
        assert math.isnan(one_task.same) and one_task.pairs.sum() == 0

    def test_summary_and_figure(self, tmp_path):
        x, skills, tasks = _make_samples()
        skills[-1] = GRASP  # a skill present in one task only: no same-skill task pair
        result = skill_similarity(x, skills, tasks)
        assert result.per_skill["grasp"]["same_median"] is None and result.per_skill["grasp"]["gap"] is None
        summary = result.summary()
        assert summary["gap"] == pytest.approx(result.same - result.different) and len(summary["matrix"]) == 3
        path = plot_skill_similarity({"a": result, "b": result}, tmp_path / "s.png")
        assert path.read_bytes()[:4] == b"\x89PNG"

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match=r"expected embeddings \[n, d\] with skills and tasks \[n\]"):
            skill_similarity(torch.zeros(3, 2), torch.zeros(2, dtype=torch.long), torch.zeros(3, dtype=torch.long))
