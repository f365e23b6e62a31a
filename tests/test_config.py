import dataclasses

import pytest

from aed_rl.config import PRESETS, ModelConfig, get_preset
from aed_rl.keys import ACTION_CHUNK_KEY, IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY
from torchrl.data import vla


def test_presets_match_the_design_scales():
    paper = get_preset("paper")
    assert (paper.model_dim, paper.video_dim, paper.layers, paper.dictionary_size) == (1024, 3072, 30, 2048)
    assert (paper.memory_queries, paper.intervals, paper.horizon, paper.interval) == (128, 8, 32, 4)
    assert paper.heads * paper.head_dim == paper.video_dim  # the 5B video expert's 24 x 128 heads
    tiny = get_preset("tiny")
    assert tiny.model_dim <= 32 and tiny.intervals == 4 and tiny.horizon == 8 and tiny.image_size == 16
    assert set(PRESETS) == {"tiny", "cpu", "paper"}


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"aed_heads": 3}, "divisible by aed_heads=3"),
        ({"history": 30}, "history=30 must be divisible by intervals=8"),
        ({"layers": 0}, "layers must be a positive int"),
        ({"execute_steps": 40}, "exceeds horizon"),
        ({"heads": 2.5}, "heads must be a positive int"),
    ],
)
def test_invalid_configs_are_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        get_preset("cpu", **overrides)


def test_unknown_preset_lists_valid_ones():
    with pytest.raises(ValueError, match=r"\['cpu', 'paper', 'tiny'\]"):
        get_preset("huge")


def test_config_is_frozen():
    with pytest.raises(Exception):
        get_preset("tiny").layers = 3  # type: ignore[misc]
    assert isinstance(get_preset("tiny").replace(layers=1), ModelConfig)


def test_keys_reuse_torchrl_vla_schema():
    assert IMAGE_KEY == vla.IMAGE_KEY and STATE_KEY == vla.STATE_KEY
    assert INSTRUCTION_KEY == vla.INSTRUCTION_KEY and ACTION_CHUNK_KEY == vla.ACTION_CHUNK_KEY


def test_the_old_width_name_is_converted_when_saved_and_refused_when_written():
    """``action_dim`` named the width d_a before it became ``model_dim`` (every module's ``action_dim`` is d_f)."""
    from aed_rl.trainers import TrainConfig

    saved = dataclasses.asdict(get_preset("tiny"))
    saved["action_dim"] = saved.pop("model_dim")  # a checkpoint from before the rename
    assert ModelConfig.from_dict(saved) == get_preset("tiny")
    with pytest.raises(ValueError, match="'action_dim' is now 'model_dim'"):
        get_preset("tiny", action_dim=64)
    with pytest.raises(ValueError, match=r"model.action_dim is now model.model_dim"):
        TrainConfig(preset="tiny", model={"action_dim": 64})
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['depth'\]"):
        ModelConfig.from_dict({**saved, "depth": 3})
