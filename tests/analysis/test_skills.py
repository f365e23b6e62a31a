import pytest
import torch

from aed_rl.analysis.skills import (
    SKILLS,
    SkillThresholds,
    history_skill_labels,
    label_dataset,
    label_episode,
    majority_label,
    skill_family,
)
from aed_rl.data import write_synthetic_dataset


def _names(labels):
    return [SKILLS[i] for i in labels.tolist()]


def _episode(hand, opening, command, grip):
    """States ``[T, 4]`` (hand xyz, opening) and actions ``[T, 4]`` (command xyz, grip) from per-step lists."""
    states = torch.cat([torch.tensor(hand, dtype=torch.float32), torch.tensor(opening)[:, None]], -1)
    actions = torch.cat([torch.tensor(command, dtype=torch.float32), torch.tensor(grip)[:, None]], -1)
    return states, actions


class TestLabelEpisode:
    def test_pick_goes_reach_grasp_transport_release(self):
        # descend 3 steps, grasp command at 3, fingers closed at 5, lift from 6, open at 8
        down, still, up = [0.0, 0, -1], [0.0, 0, 0], [0.0, 0, 1]
        states, actions = _episode(
            hand=[[0, 0, 0.3 - 0.01 * min(t, 3) + 0.01 * max(t - 6, 0)] for t in range(10)],
            opening=[1.0, 1.0, 1.0, 1.0, 0.95, 0.85, 0.8, 0.8, 0.9, 1.0],
            command=[down, down, down, still, still, still, up, up, still, still],
            grip=[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0],
        )
        assert _names(label_episode(states, actions, "pick")) == (
            ["reach"] * 3 + ["grasp"] * 3 + ["transport"] * 2 + ["release"] * 2)

    def test_transport_waits_for_the_fingers(self):
        # the hand lifts at 4 already, but the fingers have closed by 0.1 only at 6
        still, up = [0.0, 0, 0], [0.0, 0, 1]
        states, actions = _episode(hand=[[0, 0, 0.1]] * 8, opening=[1.0, 1.0, 1.0, 0.97, 0.94, 0.92, 0.86, 0.8],
                                   command=[still] * 4 + [up] * 4, grip=[0.0] * 3 + [1.0] * 5)
        assert _names(label_episode(states, actions, "pick")) == ["reach"] * 3 + ["grasp"] * 3 + ["transport"] * 2
        # fingers that never close: no transport
        states[:, 3] = 1.0
        assert _names(label_episode(states, actions, "pick")) == ["reach"] * 3 + ["grasp"] * 5

    def test_pick_without_a_grasp_command_is_all_reach(self):
        states, actions = _episode([[0, 0, 0]] * 4, [1.0] * 4, [[0.0, 0, 1]] * 4, [0.6] * 4)  # constant: no rise
        assert _names(label_episode(states, actions, "pick")) == ["reach"] * 4

    def test_push_and_pull_start_at_the_final_approach(self):
        # above the object, down to it (a turn away from the end point), then straight along +y
        hand = [[0, 0, 0.2], [0, 0, 0.1], [0, 0, 0.0], [0, 0.1, 0], [0, 0.2, 0], [0, 0.3, 0], [0, 0.3, 0]]
        command = [[0.0, 0, -1], [0.0, 0, -1], [0.0, 1, 0], [0.0, 1, 0], [0.0, 1, 0], [0.0, 0, 0], [0.0, 0, 0]]
        states, actions = _episode(hand, [1.0] * 7, command, [1.0] * 7)
        assert _names(label_episode(states, actions, "push")) == ["reach"] * 2 + ["push"] * 5
        assert _names(label_episode(states, actions, "pull")) == ["reach"] * 2 + ["pull"] * 5

    def test_a_clipped_command_that_presses_into_the_table_still_heads_for_the_end(self):
        # the command pushes down (blocked by the table) while the hand slides along +y: the executed motion counts
        hand = [[0, 0.1 * t, 0] for t in range(5)]
        states, actions = _episode(hand, [1.0] * 5, [[0.0, 0.3, -1]] * 5, [0.0] * 5)
        assert _names(label_episode(states, actions, "push")) == ["push"] * 5
        strict = SkillThresholds(min_motion=1.0)  # ignore executed motion: the command alone points down
        assert _names(label_episode(states, actions, "push", strict))[:2] == ["reach", "reach"]

    def test_reach_family_and_bad_input(self):
        states, actions = _episode([[0, 0, 0]] * 3, [1.0] * 3, [[1.0, 0, 0]] * 3, [1.0, -1.0, 1.0])
        assert _names(label_episode(states, actions, "reach")) == ["reach"] * 3
        with pytest.raises(ValueError, match="family='lift'"):
            label_episode(states, actions, "lift")
        with pytest.raises(ValueError, match=r"actions \[T, 4\].*got \[3, 4\] and \[3, 3\]"):
            label_episode(states, actions[:, :3], "push")


def test_skill_family_by_name_override_and_error():
    assert [skill_family(t) for t in ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3",
                                      "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3")] == [
        "reach", "push", "pick", "pull", "push", "push", "pick", "pull"]
    assert skill_family("push-v3", {"push-v3": "pick"}) == "pick"
    with pytest.raises(ValueError, match="no skill family for task 'task-0'.*--skill-families task-0=push"):
        skill_family("task-0")
    with pytest.raises(ValueError, match="skill family of 'task-0' is 'lift'"):
        skill_family("task-0", {"task-0": "lift"})


def test_majority_label_breaks_ties_towards_the_latest_step():
    labels = torch.tensor([[4, 4, 0, 0], [0, 4, 4, 0], [2, 2, 2, 1]])
    assert majority_label(labels).tolist() == [0, 0, 2]
    assert majority_label(labels, torch.tensor([[True, True, True, False]] * 3)).tolist() == [4, 4, 2]


def test_history_labels_of_windows_per_interval_and_window():
    # one episode starting at row 2: rows 2..9 labelled reach, reach, grasp, grasp, grasp, transport, ...
    steps = torch.tensor([5, 5, 0, 0, 1, 1, 1, 2, 2, 2])  # rows 0, 1 belong to an earlier episode
    intervals, window = history_skill_labels(steps, torch.tensor([8, 4]), torch.tensor([2, 2]), history=6,
                                             intervals=3)
    # window at 8: rows 2..7 -> intervals [0, 0], [1, 1], [1, 2]; window at 4: rows -2..3, only 2, 3 vote
    assert intervals.tolist() == [[0, 1, 2], [-1, -1, 0]]
    assert window.tolist() == [1, 0]


def test_label_dataset_labels_every_episode_with_its_tasks_family(tmp_path):
    dataset = write_synthetic_dataset(tmp_path / "ds", lengths=(5, 4, 3))  # tasks task-0, task-1, task-0
    labels = label_dataset(dataset, {"task-0": "reach", "task-1": "push"})
    assert labels.shape == (12,)
    assert set(labels[:5].tolist()) == {SKILLS.index("reach")} and set(labels[9:].tolist()) == {0}
    assert labels[5:9].tolist()[-1] == SKILLS.index("push")  # the last step is always on its final approach
    with pytest.raises(ValueError, match="task-1"):
        label_dataset(dataset, {"task-0": "reach"})
