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


def test_the_success_reward_ends_the_episode_at_the_first_solving_action():
    success = torch.tensor([False, False, False, True, False, True, True])  # action 3 solves the task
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


def _dataset(tmp_path, lengths, solved, rewards=False):
    """Episodes of ``lengths`` steps; a solved one succeeds from its second-to-last step on (as the synthetic
    datasets do: the action before it solved the task), an unsolved one never; ``rewards``: the actions'
    outcomes are kept, row ``r`` earning ``r``."""
    from tensordict import TensorDict

    from aed_rl.data import DatasetWriter, DemonstrationDataset
    from aed_rl.keys import ACTION_KEY, IMAGE_KEY, NEXT_SUCCESS_KEY, REWARD_KEY, STATE_KEY, SUCCESS_KEY

    writer = DatasetWriter(tmp_path / "ds", tasks=["a", "b"], instructions=["Do a.", "Do b."], cameras=["c"],
                           image_size=4, action_dim=2, state_dim=3, arm_mask=[True, False], capacity=sum(lengths),
                           rewards=rewards)
    row = 0
    for e, (T, ok) in enumerate(zip(lengths, solved)):
        rows = torch.arange(row, row + T, dtype=torch.float32)
        writer.add_episode(TensorDict({
            IMAGE_KEY: torch.zeros(T, 3, 4, 4, dtype=torch.uint8), STATE_KEY: rows[:, None].expand(T, 3).clone(),
            ACTION_KEY: torch.stack([rows / 100, -rows / 100], -1), REWARD_KEY: rows,
            SUCCESS_KEY: (torch.arange(T) >= T - 2) & ok, NEXT_SUCCESS_KEY: (torch.arange(T) >= T - 3) & ok},
            batch_size=[T]), task_id=e % 2)
        row += T
    writer.close()
    return DemonstrationDataset(tmp_path / "ds")


def test_a_datasets_transitions_gather_the_critics_batches(tmp_path):
    """Episodes of 12 (solved at step 10), 7 (solved at 5), 3 (solved at 1) and 6 (unsolved) steps, 4 actions a
    chunk, gamma 0.5: the transitions by hand, and the rows each batch entry is read from. The dataset keeps
    no actions' outcomes: the action before the first solved observation solved the task."""
    from aed_rl.data import MinMaxNormalizer
    from aed_rl.data.chunk_transitions import ChunkTransitionSampler
    from aed_rl.keys import ACTION_CHUNK_KEY, CHUNK_DISCOUNT_KEY, CURRENT_LATENT_KEY, INSTRUCTION_EMBEDDING_KEY, STATE_KEY

    ds = _dataset(tmp_path, (12, 7, 3, 6), (True, True, True, False))
    latents = torch.arange(len(ds), dtype=torch.float32)[:, None, None].expand(-1, 2, 3).clone()  # row r -> r
    instructions = torch.tensor([[[1.0, 1.0]], [[2.0, 2.0]]])  # task 0 -> 1, task 1 -> 2
    states = MinMaxNormalizer(torch.zeros(3), torch.full((3,), 2.0))  # x -> x - 1
    sampler = ChunkTransitionSampler(ds, latents, instructions, states, chunk_steps=4, gamma=0.5)
    # episode 0 (rows 0-11): action 9 solves; chunks at 0, 4, 8 (rows 8-9: reward gamma^1, terminal)
    # episode 1 (12-18): action 4 (row 16) solves: chunks at 12 and 16 (one action, reward 1, terminal)
    # episode 2 (19-21): action 0 solves: one chunk of one action; episode 3 (22-27, unsolved): chunks at 22
    # (ends in 26, stored) and 26 (ends after the last row: left out)
    assert sampler.rows.tolist() == [0, 4, 8, 12, 16, 19, 22]
    assert sampler.next_rows.tolist() == [4, 8, 9, 16, 16, 19, 26]  # a terminal chunk's next: read, weighted 0
    torch.testing.assert_close(sampler.reward, torch.tensor([0, 0, 0.5, 0, 1, 1, 0]))
    torch.testing.assert_close(sampler.discount, torch.tensor([0.0625, 0.0625, 0, 0.0625, 0, 0, 0.0625]))
    batch = sampler(torch.tensor([2, 5, 6]))
    assert batch[CURRENT_LATENT_KEY][:, 0, 0].tolist() == [8, 19, 22]
    assert batch["next", CURRENT_LATENT_KEY][:, 0, 0].tolist() == [9, 19, 26]
    torch.testing.assert_close(batch[STATE_KEY][:, 0], torch.tensor([7.0, 18.0, 21.0]))
    assert batch[INSTRUCTION_EMBEDDING_KEY][:, 0, 0].tolist() == [1.0, 1.0, 2.0]  # tasks 0, 0 (episode 2), 1
    rows = ds.normalizer.unnormalize(batch[ACTION_CHUNK_KEY])[..., 0] * 100  # the executed actions, the last repeated
    torch.testing.assert_close(rows, torch.tensor([[8.0, 9, 9, 9], [19, 19, 19, 19], [22, 23, 24, 25]]))
    torch.testing.assert_close(batch["next", "reward"], torch.tensor([0.5, 1.0, 0.0]))
    torch.testing.assert_close(batch[CHUNK_DISCOUNT_KEY], torch.tensor([0.0, 0.0, 0.0625]))
    with pytest.raises(ValueError, match=r"latents: expected \[28, R, c_z\]"):
        ChunkTransitionSampler(ds, latents[:5], instructions, states, chunk_steps=4, gamma=0.5)


def test_the_dense_reward_sums_the_stored_rewards_up_to_the_first_success(tmp_path):
    """Episode 0 (rows 0-11, its action 9 solves the task, as the dataset keeps), episode 1 (12-17, unsolved):
    row r earns r; 4 actions a chunk, gamma 0.5. The solved episode's steps after its success are not in its
    return."""
    from aed_rl.data import MinMaxNormalizer, check_reward, transition_buffer
    from aed_rl.data.chunk_transitions import ChunkTransitionSampler

    ds = _dataset(tmp_path, (12, 6), (True, False), rewards=True)
    args = (ds, torch.zeros(len(ds), 2, 3), torch.zeros(2, 1, 2), MinMaxNormalizer(torch.zeros(3), torch.ones(3)))
    sampler = ChunkTransitionSampler(*args, chunk_steps=4, gamma=0.5, reward="dense")
    assert sampler.rows.tolist() == [0, 4, 8, 12] and sampler.next_rows.tolist() == [4, 8, 9, 16]
    expected = [0 + 0.5 + 0.5 + 0.375, 4 + 2.5 + 1.5 + 0.875, 8 + 4.5, 12 + 6.5 + 3.5 + 1.875]
    torch.testing.assert_close(sampler.reward, torch.tensor(expected))
    torch.testing.assert_close(sampler.discount, torch.tensor([0.0625, 0.0625, 0.0, 0.0625]))
    scaled = ChunkTransitionSampler(*args, chunk_steps=4, gamma=0.5, reward="dense", reward_scale=0.1)
    torch.testing.assert_close(scaled.reward, 0.1 * torch.tensor(expected))
    torch.testing.assert_close(scaled.discount, sampler.discount)
    # the success absorbing: the terminal chunk (rows 8-9, reaching the success by the action of row 9, which
    # earned 9) adds gamma^2 * 9 / (1 - gamma) = 4.5; the bootstrapped chunks are as they were
    absorbing = ChunkTransitionSampler(*args, chunk_steps=4, gamma=0.5, reward="dense", reward_scale=0.1,
                                       absorbing_success=True)
    torch.testing.assert_close(absorbing.reward, 0.1 * torch.tensor([*expected[:2], 8 + 4.5 + 4.5, expected[3]]))
    torch.testing.assert_close(absorbing.discount, sampler.discount)
    with pytest.raises(ValueError, match="applies to reward='dense' only"):  # the success's 1 is its whole return
        ChunkTransitionSampler(*args, chunk_steps=4, gamma=0.5, absorbing_success=True)
    with pytest.raises(ValueError, match="an absorbing success needs gamma < 1"):
        ChunkTransitionSampler(*args, chunk_steps=4, gamma=1.0, reward="dense", absorbing_success=True)
    buffer = transition_buffer(sampler, 5)  # a TorchRL buffer of the transitions, batches through the sampler
    batch = buffer.sample()
    assert batch.batch_size == (5,) and set(batch["next", "reward"].tolist()) <= set(expected)
    without = _dataset(tmp_path / "old", (12,), (True,))
    with pytest.raises(ValueError, match="holds no per-step rewards"):
        check_reward(without, "dense")
    check_reward(without, "success")
    with pytest.raises(ValueError, match="reward='shaped'"):
        ChunkTransitionSampler(*args, chunk_steps=4, gamma=0.5, reward="shaped")


def test_the_critics_loss_reads_the_samplers_batches(tmp_path):
    from aed_rl.data import MinMaxNormalizer
    from aed_rl.data.chunk_transitions import ChunkTransitionSampler
    from aed_rl.modules import ChunkCritic, ObservationValue
    from aed_rl.objectives import ChunkCriticLoss

    ds = _dataset(tmp_path, (12, 7), (True, True))
    sampler = ChunkTransitionSampler(ds, torch.randn(len(ds), 2, 3), torch.randn(2, 1, 2),
                                     MinMaxNormalizer(torch.zeros(3), torch.ones(3)), chunk_steps=4, gamma=0.9)
    critic = ChunkCritic(latent_tokens=2, latent_channels=3, state_dim=3, text_tokens=1, text_dim=2, action_dim=2,
                         chunk_steps=4, hidden=8)
    out = ChunkCriticLoss(critic, ObservationValue(critic.observation_dim, hidden=8))(sampler(torch.arange(len(sampler))))
    (out["loss_q"] + out["loss_value"]).backward()
    assert all(p.grad is not None for p in critic.parameters())


def test_a_rollout_that_stops_at_its_success_is_solved_by_its_last_action():
    """A rollout ends at the step whose action solves the task: no stored observation is solved, only the
    last action's outcome (``NEXT_SUCCESS_KEY``) says so. 5 steps, 2 actions a chunk, gamma 0.5."""
    import tempfile

    from tensordict import TensorDict

    from aed_rl.data import DatasetWriter, DemonstrationDataset, MinMaxNormalizer
    from aed_rl.data.chunk_transitions import ChunkTransitionSampler, next_success
    from aed_rl.keys import ACTION_KEY, IMAGE_KEY, NEXT_SUCCESS_KEY, REWARD_KEY, STATE_KEY, SUCCESS_KEY

    path = tempfile.mkdtemp() + "/rollout"
    writer = DatasetWriter(path, tasks=["a"], instructions=["Do a."], cameras=["c"], image_size=4, action_dim=2,
                           state_dim=3, arm_mask=[True, False], capacity=5, rewards=True)
    writer.add_episode(TensorDict({
        IMAGE_KEY: torch.zeros(5, 3, 4, 4, dtype=torch.uint8), STATE_KEY: torch.zeros(5, 3),
        ACTION_KEY: torch.zeros(5, 2), SUCCESS_KEY: torch.zeros(5, dtype=torch.bool), REWARD_KEY: torch.zeros(5),
        NEXT_SUCCESS_KEY: torch.arange(5) == 4}, batch_size=[5]), task_id=0)
    writer.close()
    ds = DemonstrationDataset(path)
    assert ds.solved_episodes().tolist() == [True]
    sampler = ChunkTransitionSampler(ds, torch.zeros(5, 2, 3), torch.zeros(1, 1, 2),
                                     MinMaxNormalizer(torch.zeros(3), torch.ones(3)), chunk_steps=2, gamma=0.5)
    assert sampler.rows.tolist() == [0, 2, 4]
    torch.testing.assert_close(sampler.reward, torch.tensor([0.0, 0.0, 1.0]))
    torch.testing.assert_close(sampler.discount, torch.tensor([0.25, 0.25, 0.0]))
    # without the outcomes (a dataset written before them) the solved observation must be stored to be seen
    assert next_success(torch.tensor([False, False, False])).tolist() == [False, False, False]
