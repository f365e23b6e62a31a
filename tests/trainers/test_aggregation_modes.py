"""The paper's App. H.2 aggregation ablation through the trainer: Agg->Tok (default), Tok->Agg and MLP each
train, deploy and compute online the same dictionary input their training windows cached."""
import pytest
import torch

from aed_rl import keys
from aed_rl.modules import AggregationMode
from aed_rl.trainers import (
    CheckpointError,
    OptimConfig,
    TokenizerConfig,
    TrainConfig,
    load_checkpoint,
    load_config,
    load_policy,
    make_window_sampler,
    prepare_stages,
    save_checkpoint,
    train,
)
from aed_rl.trainers.training_buffer import empty_history, state_normalizer

#: ``TrainConfig`` changes that select each mode.
MODES = {
    "agg_tok": {},
    "tok_agg": dict(tokenizer=TokenizerConfig(aggregation="tok_agg")),
    "mlp": dict(model={"action_encoding": "mlp"}),
}


def _train(tiny_config, mode, steps=1):
    return train(tiny_config(optim=OptimConfig(steps=steps, batch_size=4), **MODES[mode]))


def _tokenizer_steps(cfg: TrainConfig):
    """FAST's ``T`` for the mode (``None``: no tokenizer)."""
    mode = cfg.aggregation_mode()
    return {AggregationMode.AGG_TOK: 1, AggregationMode.TOK_AGG: cfg.model_config().interval,
            AggregationMode.MLP: None}[mode]


@pytest.mark.render
@pytest.mark.parametrize("mode", sorted(MODES))
def test_each_mode_trains_and_its_loaded_policy_rolls_out_in_a_meta_world_env(tiny_dataset, tiny_config, mode):
    from torchrl.envs import InitTracker, TransformedEnv

    from aed_rl.collectors import make_env

    cfg = tiny_config(**MODES[mode])
    result = _train(tiny_config, mode, steps=3)
    assert len(result.losses) == 3 and torch.isfinite(torch.tensor(result.losses)).all()
    assert load_checkpoint(result.checkpoint)["deployment"]["aggregation"] == mode

    policy = load_policy(result.checkpoint, steps=2)
    assert policy.aggregator.mode is AggregationMode(mode)
    steps = _tokenizer_steps(cfg)
    assert (policy.tokenizer is None) if steps is None else policy.tokenizer.time_steps == steps
    env = TransformedEnv(make_env("reach-v3", image_size=policy.image_size, max_steps=5), InitTracker())
    try:
        rollout = env.rollout(5, policy)
    finally:
        env.close()
    assert rollout.shape == (5,) and torch.isfinite(rollout["action"]).all()


@pytest.mark.parametrize("mode", sorted(MODES))
def test_training_windows_hold_what_the_loaded_policy_computes_online(tiny_dataset, tiny_config, mode):
    cfg = tiny_config(**MODES[mode])
    policy = load_policy(_train(tiny_config, mode).checkpoint)
    prepared = prepare_stages(tiny_dataset, cfg)  # the run's cached stages
    windows = make_window_sampler(tiny_dataset, cfg, prepared, state_normalizer(tiny_dataset))
    batch = windows(torch.arange(len(tiny_dataset)))  # every step, episode starts (zero history) included
    assert set(policy.model.condition_keys) <= set(batch.keys(include_nested=True))

    online = policy.history_inputs(batch[keys.HISTORY_ACTION_KEY])
    cached = prepared.history_features()
    assert set(cached) == ({keys.AGGREGATED_ACTION_KEY} if mode == "mlp" else {keys.TOKEN_IDS_KEY, keys.TOKEN_MASK_KEY})
    for key in cached:
        assert torch.equal(online[key], batch[key]), key

    # what history dropout trains with is what the policy computes at an episode's first step
    empty = empty_history(tiny_dataset, cached)
    first_step = policy.history_inputs(torch.zeros(1, *batch[keys.HISTORY_ACTION_KEY].shape[1:]))
    for key in cached:
        assert torch.equal(first_step[key][0], empty[key]), key


def test_the_history_stage_fingerprint_and_products_change_with_the_mode(tiny_dataset, tiny_config):
    prepared = {mode: prepare_stages(tiny_dataset, tiny_config(**changes)) for mode, changes in MODES.items()}
    fingerprints = {mode: p.fingerprints for mode, p in prepared.items()}
    assert fingerprints["agg_tok"]["tokenizer"] != fingerprints["tok_agg"]["tokenizer"]
    assert "tokenizer" not in fingerprints["mlp"] and "aggregation" in fingerprints["mlp"]
    for stage in ("vae", "features"):  # downstream of the frames only: shared
        assert len({f[stage] for f in fingerprints.values()}) == 1

    mc, N = tiny_config().model_config(), len(tiny_dataset)
    assert prepared["tok_agg"].tokenizer.time_steps == mc.interval and prepared["agg_tok"].tokenizer.time_steps == 1
    assert prepared["tok_agg"].token_ids.shape == prepared["agg_tok"].token_ids.shape == (N, mc.intervals, mc.max_tokens)
    assert not torch.equal(prepared["tok_agg"].token_ids, prepared["agg_tok"].token_ids)
    mlp = prepared["mlp"]
    assert mlp.tokenizer is None and mlp.token_ids is None
    assert mlp.aggregated_actions.shape == (N, mc.intervals, tiny_dataset.manifest.action_dim)


def test_bad_or_conflicting_modes_are_refused_with_the_valid_ones():
    with pytest.raises(ValueError, match=r"aggregation='sum'; expected one of \('agg_tok', 'tok_agg'\)"):
        load_config(TrainConfig, None, ["tokenizer.aggregation=sum"])
    with pytest.raises(ValueError, match="model.action_encoding='mlp'"):
        TokenizerConfig(aggregation="mlp")
    with pytest.raises(ValueError, match="takes no tokenizer.aggregation='tok_agg'"):
        TrainConfig(model={"action_encoding": "mlp"}, tokenizer=TokenizerConfig(aggregation="tok_agg"))
    with pytest.raises(ValueError, match="tokenizer.aggregation='tok_agg' is AED's"):
        TrainConfig(policy="act", tokenizer=TokenizerConfig(aggregation="tok_agg"))


def test_a_checkpoint_whose_aggregation_does_not_rebuild_is_refused(tmp_path, tiny_dataset, tiny_config):
    state = load_checkpoint(_train(tiny_config, "agg_tok").checkpoint)
    state["deployment"]["aggregation"] = "sum"
    save_checkpoint(tmp_path / "bad_mode.pt", **state)
    with pytest.raises(CheckpointError, match="does not rebuild"):
        load_policy(tmp_path / "bad_mode.pt")
    del state["deployment"]["aggregation"]  # from before the ablation: Agg->Tok
    save_checkpoint(tmp_path / "old.pt", **state)
    assert load_policy(tmp_path / "old.pt").aggregator.mode is AggregationMode.AGG_TOK


def test_absolute_actions_keep_every_dimensions_last_command_in_training_and_online(tiny_dataset, tiny_config):
    """Eq. 2 with ``tokenizer.absolute_actions``: no dimension is summed. By hand on the first window of an
    episode's later step: each interval's endpoint is its last action, in the arm dimensions too."""
    from aed_rl.trainers.stages import history_inputs

    relative, absolute = tiny_config(), tiny_config("tokenizer.absolute_actions=true")
    mc = relative.model_config()
    k = mc.interval
    step = mc.history + 2  # a step whose whole history lies in the first episode (30 steps)
    actions = tiny_dataset.normalizer.normalize(tiny_dataset.steps.get(keys.ACTION_KEY)[step - mc.history:step].float())
    intervals = actions.reshape(mc.intervals, k, -1)
    ours = history_inputs(tiny_dataset, absolute)[step]
    torch.testing.assert_close(ours, intervals[:, -1])
    summed = history_inputs(tiny_dataset, relative)[step]
    arm = torch.tensor(tiny_dataset.manifest.arm_mask)
    torch.testing.assert_close(summed, torch.where(arm, intervals.sum(1), intervals[:, -1]))
    # the checkpoint records the dimensions it summed (none), so the policy computes online what it cached
    result = train(absolute.replace(optim=OptimConfig(steps=1, batch_size=4)))
    assert load_checkpoint(result.checkpoint)["deployment"]["arm_mask"] == [False] * len(arm)
    policy = load_policy(result.checkpoint)
    prepared = prepare_stages(tiny_dataset, absolute)
    batch = make_window_sampler(tiny_dataset, absolute, prepared, state_normalizer(tiny_dataset))(torch.arange(40))
    online = policy.history_inputs(batch[keys.HISTORY_ACTION_KEY])
    assert torch.equal(online[keys.TOKEN_IDS_KEY], batch[keys.TOKEN_IDS_KEY])
    # the default leaves the tokenizer stage's fingerprint as it was before the switch (and tokenizer.pretrained)
    from aed_rl.trainers.stage_cache import StageCache, fingerprint

    cache = StageCache(tiny_dataset.path / "cache")
    before = fingerprint("tokenizer", cache.dataset_key(tiny_dataset),
                         {"scale": 10.0, "min_frequency": 1, "aggregation": "agg_tok"}, mc.history, mc.intervals,
                         mc.dictionary_size, mc.max_tokens)
    assert prepare_stages(tiny_dataset, relative).fingerprints["tokenizer"] == before
    assert prepared.fingerprints["tokenizer"] != before
