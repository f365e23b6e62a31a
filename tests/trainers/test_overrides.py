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
