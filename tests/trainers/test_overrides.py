import math
from dataclasses import dataclass, field

import pytest

from aed_rl.trainers.overrides import apply_overrides, config_to_dict, load_config


@dataclass(frozen=True)
class _Optim:
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)


@dataclass(frozen=True)
class _Train:
    steps: int = 10
    tasks: tuple[str, ...] = ("reach",)
    preset: str = "cpu"
    bf16: bool = False
    resume: str | None = None
    optim: _Optim = field(default_factory=_Optim)

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")


def test_overrides_are_typed_and_nested():
    cfg = apply_overrides(_Train(), ["steps=20", "optim.lr=3e-4", 'tasks=["push", "reach"]', "preset=tiny",
                                     "bf16=true", "optim.betas=[0.8, 0.9]", "resume=runs/x"])
    assert cfg == _Train(steps=20, tasks=("push", "reach"), preset="tiny", bf16=True, resume="runs/x",
                         optim=_Optim(lr=3e-4, betas=(0.8, 0.9)))
    assert isinstance(cfg.optim.lr, float) and isinstance(cfg.tasks, tuple)


@pytest.mark.parametrize(
    "override, error, match",
    [
        ("stepz=3", ValueError, r"unknown key\(s\) \['stepz'\]; valid: \['bf16', 'optim'"),
        ("optim.momentum=3", ValueError, r"optim: unknown key\(s\) \['momentum'\]"),
        ("steps=1.5", TypeError, "steps: expected an integer"),
        ("bf16=yes", TypeError, "bf16: expected true/false"),
        ("steps=0", ValueError, "steps must be >= 1"),
        ("steps", ValueError, "section.field=value"),
        ("preset.x=1", ValueError, "'preset' is not a config section"),
    ],
)
def test_bad_overrides_name_the_key(override, error, match):
    with pytest.raises(error, match=match):
        apply_overrides(_Train(), [override])


def test_toml_file_then_overrides(tmp_path):
    path = tmp_path / "exp.toml"
    path.write_text('steps = 50\ntasks = ["door-open"]\n[optim]\nlr = 1e-3\n')
    cfg = load_config(_Train, path, ["optim.lr=2e-3"])
    assert cfg.steps == 50 and cfg.tasks == ("door-open",) and cfg.optim.lr == 2e-3
    assert config_to_dict(cfg)["optim"] == {"lr": 2e-3, "betas": (0.9, 0.95)}
    path.write_text("[optim]\nwarmup = 3\n")
    with pytest.raises(ValueError, match="optim: unknown key"):
        load_config(_Train, path)
    path.write_text("steps = = 3")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(_Train, path)
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        load_config(_Train, tmp_path / "nope.toml")


def test_the_reference_profile_sets_the_released_codes_settings_and_later_overrides_win():
    from aed_rl.trainers import TrainConfig, load_config

    cfg = load_config(TrainConfig, None, ["loss.transition_weight=0.5", "profile=reference", "loss.video_weight=2"])
    loss = cfg.loss
    assert (loss.time_weighting, loss.time_weight_subtract_minimum, loss.transition_loss) == (True, True, "normalized_mse")
    assert (loss.transition_target_projection, loss.interval_sampler) == (True, "start_span_from_current")
    assert loss.transition_weight == 0.003 and loss.video_weight == 2  # the profile over the earlier override
    assert cfg.model == {"action_encoding": "tokens_projected", "transition_inputs": "reference"}
    assert load_config(TrainConfig, None, ["profile=reference", "loss.transition_weight=0.01"]).loss.transition_weight == 0.01
    with pytest.raises(ValueError, match=r"unknown profile 'nope'; available: \['reference'\]"):
        load_config(TrainConfig, None, ["profile=nope"])


@pytest.mark.slow
def test_a_run_under_the_reference_profile_trains_resumes_and_deploys(tmp_path, tiny_dataset, tiny_config):
    from aed_rl.trainers import load_checkpoint, load_policy, train

    result = train(tiny_config("profile=reference", "optim.steps=4", "checkpoint_every=2"))
    assert result.steps == 4 and all(map(math.isfinite, result.losses))
    saved = load_checkpoint(result.checkpoint)
    assert "transition_predictor.action_positions" in saved["model"] and saved["config"]["loss"]["time_weighting"]
    policy = load_policy(result.checkpoint)
    assert policy.model.action_encoding == "tokens_projected"
    longer = train(tiny_config("profile=reference", "optim.steps=6", "checkpoint_every=2"), resume=True)
    assert longer.steps == 6
