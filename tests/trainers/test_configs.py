from pathlib import Path

import pytest

from aed_rl.demo import DEMO_OVERRIDES, demo_config
from aed_rl.trainers import TrainConfig, load_config

CONFIGS = Path(__file__).parents[2] / "aed_rl" / "configs"


@pytest.mark.parametrize("name", ["tiny.toml", "demo_cpu.toml", "mt10_cpu.toml"])
def test_every_config_file_loads_and_validates(name):
    cfg = load_config(TrainConfig, CONFIGS / name, ["dataset=data/x"])
    assert cfg.dataset == "data/x" and cfg.model_config().history % cfg.model_config().intervals == 0


def test_demo_config_is_the_config_file_with_the_demo_overrides():
    from_file = load_config(TrainConfig, CONFIGS / "demo_cpu.toml", ["dataset=d", "run_dir=r", *DEMO_OVERRIDES])
    assert from_file == demo_config("w", "d").replace(run_dir="r")
    assert from_file.history_dropout == 0.5 and from_file.model_switches()["state_conditioning"] == "token+actions"
    assert from_file.threads == 2 and from_file.optim.steps == 1300


def test_overrides_reach_nested_sections_and_ablations():
    cfg = load_config(TrainConfig, CONFIGS / "tiny.toml", ["optim.lr=3e-4", "model.layers=1", "ablation=-AED"])
    assert cfg.optim.lr == 3e-4 and cfg.model_config().layers == 1
    assert cfg.model_switches()["prefix"] == "none" and not cfg.loss_config().transition
    with pytest.raises(ValueError, match="unknown key"):
        load_config(TrainConfig, None, ["optim.learning_rate=1"])
    with pytest.raises(ValueError, match="ablation"):
        TrainConfig(ablation="-XYZ")


@pytest.mark.parametrize("override, key", [
    ("optim.lr=inf", "lr"), ("optim.lr=nan", "lr"), ("optim.grad_clip=inf", "grad_clip"),
    ("optim.weight_decay=nan", "weight_decay"), ("optim.weight_decay=inf", "weight_decay"),
    ("optim.final_lr=nan", "final_lr"), ("optim.betas=[0.9, nan]", "betas"), ("optim.ema_decay=nan", "ema_decay"),
    ("vae.lr=inf", "lr"), ("vae.kl_weight=nan", "kl_weight"), ("vae.kl_weight=-1.0", "kl_weight"),
    ("tokenizer.scale=inf", "scale"), ("baseline.act_kl_weight=nan", "act_kl_weight"),
    ("loss.tau_shift=inf", "tau_shift"), ("history_dropout=nan", "history_dropout"),
])
def test_non_finite_or_out_of_range_numbers_are_refused_naming_the_key(override, key):
    with pytest.raises(ValueError, match=rf"\b{key}\b.*(nan|inf|-1\.0)"):
        load_config(TrainConfig, CONFIGS / "tiny.toml", [override])


def test_the_mt_stride_and_the_flow_time_shift_have_one_value_each():
    # the windows space frames by k = history / V, the MT loss reads k = horizon / V actions per interval
    shorter = {"horizon": 4, "execute_steps": 4}  # the tiny preset's history is 8
    with pytest.raises(ValueError, match=r"model.horizon=4 .* model.history=8"):
        TrainConfig(preset="tiny", model=shorter)
    assert TrainConfig(preset="tiny", model=shorter, ablation="-MT").model_config().horizon == 4  # no MT: no k
    # training samples flow times with loss.tau_shift, the deployed sampler integrates with model.tau_shift
    with pytest.raises(ValueError, match=r"loss.tau_shift=2.0 .* model.tau_shift=5.0"):
        load_config(TrainConfig, CONFIGS / "tiny.toml", ["loss.tau_shift=2.0"])
    cfg = load_config(TrainConfig, CONFIGS / "tiny.toml", ["loss.tau_shift=2.0", "model.tau_shift=2.0"])
    assert cfg.loss_config().tau_shift == cfg.model_config().tau_shift == 2.0
