"""Checkpoints written before the redesign (commit 10b3efe: ``ModelConfig.action_dim`` was still the expert
width) load with today's code and act as they did then.

``legacy/`` holds one checkpoint per policy kind (and AED's MLP action encoding) and ``actions.pt``, the
actions each loaded policy gave at that commit on :func:`observations`; ``legacy/make_legacy_checkpoints.py``
wrote them (its docstring says how to rerun it).
"""
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType, set_exploration_type

from aed_rl.modules.experts import current_layer_name
from aed_rl.modules.world_action_model import LEGACY_PARAMETER_NAMES
from aed_rl.trainers import load_checkpoint, load_policy

LEGACY = Path(__file__).parent / "legacy"
#: checkpoint -> the policy kind it deploys as
KINDS = {"aed": "aed", "aed_mlp": "aed", "flow_matching": "flow_matching", "act": "act", "diffusion": "diffusion"}
#: envs, steps of the observation sequence, and the step at which env 1 starts a new episode
ENVS, STEPS, RESET_AT = 2, 7, 4


def observations() -> list[TensorDict]:
    """``STEPS`` env-like observations of ``ENVS`` envs (16 px frames, 7-D state, the dataset's instructions)."""
    g = torch.Generator().manual_seed(0)
    return [TensorDict({
        ("observation", "image"): torch.randint(0, 256, (ENVS, 3, 16, 32), generator=g, dtype=torch.uint8),
        ("observation", "state"): torch.randn(ENVS, 7, generator=g),
        "language_instruction": ["Do task 0.", "Do task 1."],
        "is_init": torch.tensor([[t == 0], [t in (0, RESET_AT)]]),
    }, [ENVS]) for t in range(STEPS)]


def act(policy, steps: list[TensorDict], deterministic: bool) -> torch.Tensor:
    """The policy's actions ``[STEPS, ENVS, d_f]`` on ``steps`` (seeded; zero noise when ``deterministic``)."""
    torch.manual_seed(0)
    policy.reset()
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(mode):
        return torch.stack([policy(td.clone())["action"] for td in steps])


@pytest.fixture(scope="module")
def expected():
    return torch.load(LEGACY / "actions.pt", weights_only=True)


def test_the_legacy_checkpoints_use_the_old_name_of_the_expert_width():
    for name in KINDS:
        model_config = load_checkpoint(LEGACY / f"{name}.pt")["deployment"]["model_config"]
        assert "action_dim" in model_config and "model_dim" not in model_config


@pytest.mark.parametrize("name", sorted(KINDS))
@pytest.mark.parametrize("deterministic", [True, False], ids=["deterministic", "seeded"])
def test_a_legacy_checkpoint_loads_and_acts_as_before(expected, name, deterministic):
    policy = load_policy(LEGACY / f"{name}.pt")
    assert policy.kind == KINDS[name]
    actions = act(policy, observations(), deterministic)
    mode = "deterministic" if deterministic else "random"
    torch.testing.assert_close(actions, expected[name][mode], rtol=1e-4, atol=1e-5)


def test_an_interrupted_legacy_run_resumes_as_it_would_have(tmp_path):
    """``legacy/aed_run.pt`` stopped at step 3 of a run at 10b3efe (``legacy/make_legacy_run.py``): its config
    names the expert width ``model.action_dim`` and its optimiser state follows the parameter order before the
    prefix moved into ``model.prefix``. Resumed today to step 6 it ends where that commit's resume ended."""
    import shutil

    from aed_rl.data import write_synthetic_dataset
    from aed_rl.trainers import TrainConfig, load_config, train

    write_synthetic_dataset(tmp_path / "ds", lengths=(30, 25, 40, 20))
    (tmp_path / "run").mkdir()
    shutil.copy(LEGACY / "aed_run.pt", tmp_path / "run" / "checkpoint.pt")
    saved = load_checkpoint(LEGACY / "aed_run.pt")["config"]
    saved["model"] = {"model_dim": saved["model"].pop("action_dim"), **saved["model"]}
    cfg = load_config(TrainConfig, None, [
        f"dataset={tmp_path / 'ds'}", f"run_dir={tmp_path / 'run'}", "preset=tiny", "progress=false", "threads=1",
        "log_every=2", *(f"model.{k}={v}" for k, v in saved["model"].items()),
        *(f"vae.{k}={v}" for k, v in saved["vae"].items()), *(f"features.{k}={v}" for k, v in saved["features"].items()),
        "optim.steps=6", "optim.batch_size=4", "optim.lr=1e-3"])
    end = load_checkpoint(train(cfg, resume=True).checkpoint)["model"]
    expected = torch.load(LEGACY / "aed_run_end.pt", weights_only=True)
    renamed = {current_layer_name(now + name[len(before):]): value for name, value in expected.items()
               for before, now in [next(((b, n) for b, n in LEGACY_PARAMETER_NAMES if name.startswith(b)), ("", ""))]}
    assert renamed.keys() == end.keys()
    for name, summary in renamed.items():
        weight = end[name].double()
        torch.testing.assert_close(torch.stack([weight.sum(), weight.square().sum()]), summary, rtol=1e-5, atol=1e-7,
                                   msg=lambda m: f"{name}: {m}")
