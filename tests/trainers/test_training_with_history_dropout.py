"""TrainConfig.history_dropout through the trainer: the buffer's windows get the first step's history, a run
trains and records it, and the baselines (no past actions) refuse it."""
import pytest
import torch

from aed_rl import keys
from aed_rl.data import HistoryDropout
from aed_rl.trainers import load_checkpoint, make_window_sampler, prepare_stages, train
from aed_rl.trainers.training_buffer import empty_history, make_training_buffer, state_normalizer


def test_fully_dropped_windows_hold_the_history_of_an_episode_start(tiny_dataset, tiny_config):
    cfg = tiny_config()
    prepared = prepare_stages(tiny_dataset, cfg)
    features = prepared.history_features()
    starts = (tiny_dataset.steps[keys.STEP_KEY] == 0).nonzero().squeeze(-1)
    empty = empty_history(tiny_dataset, features)
    for key, values in features.items():
        assert torch.equal(empty[key], values[starts[-1]])
        assert not (values == empty[key]).flatten(1).all(1).all()  # later steps hold other histories

    sampler = make_window_sampler(tiny_dataset, cfg, prepared, state_normalizer(tiny_dataset))
    buffer = make_training_buffer(tiny_dataset, sampler, 16, history_dropout=HistoryDropout(empty, 1.0))
    batch = buffer.sample()
    assert (batch[keys.STEP_KEY] > 0).any()
    for key in features:
        assert (batch[key] == empty[key]).all(), key
    own = sampler(sampler.rows(batch[keys.EPISODE_ID_KEY], batch[keys.STEP_KEY]))
    for key in (keys.STATE_KEY, keys.HISTORY_LATENT_KEY, keys.ACTION_CHUNK_KEY):  # the rest is the window's own
        assert torch.equal(batch[key], own[key]), key


def test_a_run_with_history_dropout_trains_and_records_it(tiny_dataset, tiny_config):
    result = train(tiny_config(history_dropout=0.5))
    assert torch.isfinite(torch.tensor(result.losses)).all()
    assert load_checkpoint(result.checkpoint)["config"]["history_dropout"] == 0.5


def test_history_dropout_is_refused_outside_0_1_and_for_the_baselines(tiny_config):
    with pytest.raises(ValueError, match=r"history_dropout=-0.1; expected a probability in \[0, 1\]"):
        tiny_config(history_dropout=-0.1)
    with pytest.raises(ValueError, match="history_dropout is AED's; policy='act' sees no past actions"):
        tiny_config(policy="act", history_dropout=0.5)


@pytest.mark.parametrize("switches", [{"prefix": "vision_only"}, {}])
def test_dropout_acts_only_on_a_history_the_model_reads(tiny_dataset, tiny_config, tmp_path, switches):
    """Vision-only reads no past actions: dropout leaves its run exactly as it is (not even an RNG draw);
    the full model's run changes."""
    def losses(p: float, name: str) -> list[float]:
        return train(tiny_config(history_dropout=p, model=switches, run_dir=str(tmp_path / name))).losses

    same = losses(0.0, "off") == losses(1.0, "on")
    assert same == (switches.get("prefix") == "vision_only")
