"""Windows of data gathered after training: the run's frozen stages and normalisation, expert labels as the
action target, no video or MT target on labelled windows, mixed with the demonstrations at a set ratio."""
import dataclasses

import pytest
import torch
from tensordict import TensorDict

from aed_rl import keys
from aed_rl.data import DatasetWriter, DemonstrationDataset
from aed_rl.finetuning import extra_buffer, extra_window_sampler, frozen_stages, mixed_buffer, window_rows
from aed_rl.trainers import make_training_buffer, make_window_sampler, prepare_stages, state_normalizer
from aed_rl.trainers.policy_kinds import build_network, make_policy_loss, network_dims

H = 8  # the tiny preset's horizon


def _labelled_dataset(path, demos, lengths=(9, 13), every=4, seed=1):
    """Rollouts of the demos' tasks with an expert label every ``every`` steps (the last ones cut short)."""
    m = demos.manifest
    writer = DatasetWriter(path, tasks=m.tasks, instructions=m.instructions, cameras=m.cameras,
                           image_size=m.image_size, action_dim=m.action_dim, state_dim=m.state_dim,
                           arm_mask=m.arm_mask, capacity=sum(lengths), label_horizon=H)
    g = torch.Generator().manual_seed(seed)
    for e, T in enumerate(lengths):
        labelled = torch.arange(T) % every == 0
        valid = labelled[:, None] & (torch.arange(H) < torch.randint(1, H + 1, (T, 1), generator=g))
        chunk = (torch.rand(T, H, m.action_dim, generator=g) * 2 - 1) * valid[..., None]
        writer.add_episode(TensorDict({
            keys.IMAGE_KEY: torch.randint(0, 256, (T, *m.image_shape), dtype=torch.uint8, generator=g),
            keys.STATE_KEY: torch.randn(T, m.state_dim, generator=g),
            keys.ACTION_KEY: torch.rand(T, m.action_dim, generator=g) * 2 - 1,
            keys.SUCCESS_KEY: torch.zeros(T, dtype=torch.bool),
            keys.EXPERT_CHUNK_KEY: chunk, keys.EXPERT_CHUNK_VALID_KEY: valid,
            keys.EXPERT_ACTED_KEY: torch.zeros(T, dtype=torch.bool)}, [T]), task_id=e % len(m.tasks))
    writer.close()
    return DemonstrationDataset(path)


@pytest.fixture
def run(tmp_path, tiny_dataset, tiny_config):
    cfg = tiny_config()
    return cfg, tiny_dataset, prepare_stages(tiny_dataset, cfg)


def test_the_frozen_stages_applied_to_the_demonstrations_give_back_their_own_products(run):
    cfg, demos, prepared = run
    again = frozen_stages(demos, demos, cfg, prepared)
    assert torch.equal(again.token_ids, prepared.token_ids) and torch.equal(again.token_mask, prepared.token_mask)
    torch.testing.assert_close(again.latents, prepared.latents)
    torch.testing.assert_close(again.targets, prepared.targets)
    assert again.vae is prepared.vae and torch.equal(again.instructions, prepared.instructions)


def test_labelled_windows_read_the_learners_past_and_target_the_experts_chunk(run, tmp_path):
    cfg, demos, prepared = run
    labelled = _labelled_dataset(tmp_path / "labelled", demos)
    states = state_normalizer(demos)
    sampler = extra_window_sampler(labelled, demos, cfg, frozen_stages(labelled, demos, cfg, prepared), states)
    rows = window_rows(labelled)
    assert rows.tolist() == [0, 4, 8, 9, 13, 17, 21]  # the labelled steps of both episodes
    window = sampler(rows)
    valid = labelled.steps.get(keys.EXPERT_CHUNK_VALID_KEY)[rows]
    expected = demos.normalizer.normalize(labelled.steps.get(keys.EXPERT_CHUNK_KEY)[rows]) * valid[..., None]
    torch.testing.assert_close(window[keys.ACTION_CHUNK_KEY], expected)
    assert torch.equal(window[keys.ACTION_IS_PAD_KEY], ~valid)
    assert window[keys.FUTURE_IS_PAD_KEY].all()  # no video or MT target: the learner's future is not the expert's
    # the history is the learner's executed actions, normalised with the demonstrations' statistics
    t = 13  # episode 1, step 4: its history holds the episode's steps 0..3 after H_h - 4 empty ones
    actions = demos.normalizer.normalize(labelled.steps.get(keys.ACTION_KEY)[9:13])
    history = window[keys.HISTORY_ACTION_KEY][rows.tolist().index(t)]
    torch.testing.assert_close(history[-4:], actions)
    assert (history[:-4] == 0).all()
    torch.testing.assert_close(window[keys.STATE_KEY], states.normalize(labelled.steps.get(keys.STATE_KEY)[rows]))
    # the same keys as the demonstrations' windows: the two buffers mix
    demo_window = make_window_sampler(demos, cfg, prepared, states)(torch.tensor([0]))
    assert set(window.keys(True, True)) == set(demo_window.keys(True, True))


def test_a_labelled_batch_trains_the_action_term_only(run, tmp_path):
    cfg, demos, prepared = run
    labelled = _labelled_dataset(tmp_path / "labelled", demos)
    sampler = extra_window_sampler(labelled, demos, cfg, frozen_stages(labelled, demos, cfg, prepared),
                                   state_normalizer(demos))
    dims = network_dims(cfg, demos, prepared)
    network = build_network(cfg.policy, dataclasses.asdict(cfg.model_config()), dims,
                            switches=cfg.model_switches(), baseline=dataclasses.asdict(cfg.baseline))
    out = make_policy_loss(cfg, network, dims)(sampler(window_rows(labelled)))
    assert float(out["loss_action_fm"].detach()) > 0
    assert float(out["loss_video_fm"]) == 0.0
    if "loss_transition" in out.keys():
        assert float(out["loss_transition"]) == 0.0


def test_the_mixed_buffer_draws_the_demonstrations_at_the_set_ratio(run, tmp_path):
    cfg, demos, prepared = run
    labelled = _labelled_dataset(tmp_path / "labelled", demos)
    states = state_normalizer(demos)
    demo_buffer = make_training_buffer(demos, make_window_sampler(demos, cfg, prepared, states), 8)
    extra = extra_buffer(labelled, extra_window_sampler(labelled, demos, cfg, frozen_stages(labelled, demos, cfg,
                                                                                            prepared), states), 8)
    assert len(extra) == 7
    buffer = mixed_buffer(demo_buffer, [extra], demo_fraction=0.75, batch_size=8, slices=4)
    torch.manual_seed(0)
    labelled_share = []
    for _ in range(200):
        batch = buffer.sample()
        assert batch.shape == (4, 2)
        labelled_share.append(float(batch[keys.FUTURE_IS_PAD_KEY].all(-1).float().mean()))
    share = sum(labelled_share) / len(labelled_share)
    assert 0.2 < share < 0.3  # 1 - demo_fraction, within sampling noise (800 slices)
    with pytest.raises(ValueError, match="multiple of slices"):
        mixed_buffer(demo_buffer, [extra], demo_fraction=0.5, batch_size=6, slices=4)
    with pytest.raises(ValueError, match="demo_fraction"):
        mixed_buffer(demo_buffer, [extra], demo_fraction=1.0, batch_size=8)


def test_data_of_other_tasks_or_labels_of_another_horizon_are_refused(run, tmp_path):
    cfg, demos, prepared = run
    from aed_rl.data import write_synthetic_dataset

    other = write_synthetic_dataset(tmp_path / "other", num_tasks=3)
    with pytest.raises(ValueError, match="tasks"):
        frozen_stages(other, demos, cfg, prepared)
    labelled = _labelled_dataset(tmp_path / "labelled", demos)
    with pytest.raises(ValueError, match="model.horizon=4"):
        extra_window_sampler(labelled, demos, cfg.replace(model={"horizon": 4, "history": 4}),
                             frozen_stages(labelled, demos, cfg, prepared), state_normalizer(demos))


def test_a_labelled_dataset_round_trips_and_refuses_episodes_without_labels(tmp_path, tiny_dataset):
    labelled = _labelled_dataset(tmp_path / "labelled", tiny_dataset)
    assert labelled.manifest.label_horizon == H
    assert labelled.steps.get(keys.EXPERT_CHUNK_KEY).shape == (22, H, 4)
    m = tiny_dataset.manifest
    writer = DatasetWriter(tmp_path / "bad", tasks=m.tasks, instructions=m.instructions, cameras=m.cameras,
                           image_size=m.image_size, action_dim=4, state_dim=7, arm_mask=m.arm_mask, capacity=10,
                           label_horizon=H)
    episode = tiny_dataset.episode(0)[:3].select(*(keys.IMAGE_KEY, keys.STATE_KEY, keys.ACTION_KEY, keys.SUCCESS_KEY))
    with pytest.raises(ValueError, match="expert"):
        writer.add_episode(episode.to_tensordict(), 0)


def test_solved_only_keeps_the_windows_of_the_episodes_that_reached_a_success(tmp_path):
    from tests.data.test_chunk_transitions import _dataset

    ds = _dataset(tmp_path, (4, 3, 2), (True, False, True))  # rows 0-3, 4-6, 7-8
    assert window_rows(ds).tolist() == list(range(9))
    assert window_rows(ds, solved_only=True).tolist() == [0, 1, 2, 3, 7, 8]
    unsolved = _dataset(tmp_path / "b", (3,), (False,))
    with pytest.raises(ValueError, match="no solved episode, so no training window"):
        extra_buffer(unsolved, None, 4, solved_only=True)
