from pathlib import Path

import pytest

from aed_rl.demo import demo_config
from aed_rl.trainers import TrainConfig, load_config

CONFIGS = Path(__file__).parents[2] / "configs"


@pytest.mark.parametrize("name", ["tiny.toml", "demo_cpu.toml", "mt10_cpu.toml"])
def test_every_config_file_loads_and_validates(name):
    cfg = load_config(TrainConfig, CONFIGS / name, ["dataset=data/x"])
    assert cfg.dataset == "data/x" and cfg.model_config().history % cfg.model_config().intervals == 0


def test_demo_config_file_matches_the_demo():
    from_file = load_config(TrainConfig, CONFIGS / "demo_cpu.toml", ["dataset=d", "run_dir=r"])
    assert from_file == demo_config("w", "d").replace(run_dir="r")


def test_overrides_reach_nested_sections_and_ablations():
    cfg = load_config(TrainConfig, CONFIGS / "tiny.toml", ["optim.lr=3e-4", "model.layers=1", "ablation=-AED"])
    assert cfg.optim.lr == 3e-4 and cfg.model_config().layers == 1
    assert cfg.model_switches()["prefix"] == "none" and not cfg.loss_config().transition
    with pytest.raises(ValueError, match="unknown key"):
        load_config(TrainConfig, None, ["optim.learning_rate=1"])
    with pytest.raises(ValueError, match="ablation"):
        TrainConfig(ablation="-XYZ")
