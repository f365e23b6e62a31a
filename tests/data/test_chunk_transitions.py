"""The macro-step view of an episode: one transition per executed chunk, hand-computed."""
import pytest
import torch

from aed_rl.data.chunk_transitions import chunk_transitions, success_reward


def test_a_truncated_episode_bootstraps_every_chunk_the_last_with_its_own_length():
    # 7 steps, 3 actions a chunk, gamma 0.9: chunks at 0, 3, 6 of lengths 3, 3, 1
    reward = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0])
    t = chunk_transitions(reward, 3, 0.9, terminal=False)
    assert t.start.tolist() == [0, 3, 6] and t.length.tolist() == [3, 3, 1] and t.next_start.tolist() == [3, 6, 7]
    expected = [1 + 0.9 * 2 + 0.81 * 3, 4 + 0.9 * 5 + 0.81 * 6, 7.0]
    torch.testing.assert_close(t.reward, torch.tensor(expected))
    torch.testing.assert_close(t.discount, torch.tensor([0.9**3, 0.9**3, 0.9]))


def test_a_terminated_episode_does_not_bootstrap_its_last_chunk():
    t = chunk_transitions(torch.ones(6), 3, 0.5, terminal=True)
    torch.testing.assert_close(t.reward, torch.tensor([1.75, 1.75]))
    torch.testing.assert_close(t.discount, torch.tensor([0.125, 0.0]))


def test_the_success_reward_ends_the_episode_at_the_first_solving_step():
    success = torch.tensor([False, False, False, True, False, True, True])
    reward, steps, terminal = success_reward(success)
    assert reward.tolist() == [0, 0, 0, 1] and steps == 4 and terminal
    t = chunk_transitions(reward, 3, 0.9, terminal=terminal)
    torch.testing.assert_close(t.reward, torch.tensor([0.0, 1.0]))  # the solving step opens the second chunk
    torch.testing.assert_close(t.discount, torch.tensor([0.9**3, 0.0]))
    reward, steps, terminal = success_reward(torch.zeros(5, dtype=torch.bool))
    assert reward.tolist() == [0] * 5 and steps == 5 and not terminal  # unsolved: cut by the step limit


def test_a_chunk_of_one_action_is_the_one_step_view():
    reward = torch.tensor([0.5, -1.0, 2.0])
    t = chunk_transitions(reward, 1, 0.99, terminal=False)
    torch.testing.assert_close(t.reward, reward)
    torch.testing.assert_close(t.discount, torch.full((3,), 0.99))


@pytest.mark.parametrize("args, message", [((torch.ones(3), 0, 0.9), "chunk_steps must be a positive int"),
                                           ((torch.ones(3), 2, 0.0), r"gamma must lie in \(0, 1\]"),
                                           ((torch.ones(0), 2, 0.9), "expected a non-empty")])
def test_bad_settings_are_refused(args, message):
    with pytest.raises(ValueError, match=message):
        chunk_transitions(*args, terminal=False)
