"""The peer baselines (flow matching, ACT, diffusion) through the same train -> checkpoint -> load_policy -> evaluate."""
from pathlib import Path

import pytest
import torch

from aed_rl.cli import main
from aed_rl.modules import ACTPlanner, ActionTransformer, ChunkPolicy, DiffusionPlanner, FlowMatchingSampler
from aed_rl.trainers import (
    POLICY_KINDS,
    BaselineConfig,
    CheckpointError,
    OptimConfig,
    TrainConfig,
    load_checkpoint,
    load_config,
    load_policy,
    save_checkpoint,
    train,
)

CONFIGS = Path(__file__).parents[2] / "aed_rl" / "configs"
PLANNERS = {"flow_matching": FlowMatchingSampler, "act": ACTPlanner, "diffusion": DiffusionPlanner}


def _train(tiny_config, kind, steps=8):
    return train(tiny_config(policy=kind, baseline=BaselineConfig(diffusion_steps=10),
                             optim=OptimConfig(steps=steps, batch_size=8, lr=1e-3)))


@pytest.mark.render
@pytest.mark.parametrize("kind", sorted(PLANNERS))
def test_each_baseline_trains_checkpoints_loads_as_its_kind_and_is_evaluated(tmp_path, tiny_dataset, tiny_config,
                                                                            kind):
    from aed_rl.collectors import evaluate

    result = _train(tiny_config, kind)
    losses = torch.tensor(result.losses)
    assert len(losses) == 8 and torch.isfinite(losses).all()
    assert losses[-3:].mean() < losses[:3].mean()  # learning, on the same windows AED trains on
    state = load_checkpoint(result.checkpoint)
    assert state["config"]["policy"] == state["deployment"]["policy"] == kind

    policy = load_policy(result.checkpoint)
    assert isinstance(policy, ChunkPolicy) and policy.kind == kind and isinstance(policy.planner, PLANNERS[kind])
    out = evaluate(policy, "reach-v3", 1, max_steps=6, progress=False, env_kwargs={"image_size": policy.image_size})
    record = out["records"][0]
    assert record["error"] is None and record["length"] == 6


def test_unknown_policy_kinds_are_refused_with_the_valid_ones():
    valid = r"\('aed', 'flow_matching', 'act', 'diffusion'\)"
    with pytest.raises(ValueError, match=rf"policy='bc'; expected one of {valid}"):
        load_config(TrainConfig, None, ["policy=bc"])
    with pytest.raises(ValueError, match="AED's; policy='act' takes neither"):
        TrainConfig(policy="act", ablation="-MT")
    with pytest.raises(ValueError, match="AED's; policy='diffusion' takes neither"):
        TrainConfig(policy="diffusion", model={"prefix": "none"})
    with pytest.raises(ValueError, match=r"switches \['state_conditioning'\] are AED's; policy='act'"):
        TrainConfig(policy="act", model={"state_conditioning": "token+actions"})  # ACT's state is in its flat input
    assert POLICY_KINDS == ("aed", "flow_matching", "act", "diffusion")


def test_a_checkpoint_keeps_its_kind_resume_and_load_refuse_others(tmp_path, tiny_dataset, tiny_config):
    result = _train(tiny_config, "act", steps=2)
    with pytest.raises(ValueError, match="policy='act' \\(this run: 'flow_matching'\\)"):
        train(tiny_config(policy="flow_matching", optim=OptimConfig(steps=3, batch_size=8)), resume=True)
    with pytest.raises(ValueError, match="takes no \\['steps'\\]"):
        load_policy(result.checkpoint, steps=2)  # DDPM/ACT have no Euler steps
    state = load_checkpoint(result.checkpoint)
    state["deployment"]["policy"] = "bc"
    save_checkpoint(tmp_path / "foreign_kind.pt", **state)
    with pytest.raises(CheckpointError, match="policy kind 'bc' is not one of"):
        load_policy(tmp_path / "foreign_kind.pt")


def test_train_command_picks_a_baseline(tmp_path, tiny_dataset, capsys):
    assert main(["train", "--config", str(CONFIGS / "tiny.toml"), f"dataset={tiny_dataset.path}",
                 f"run_dir={tmp_path / 'run'}", "policy=flow_matching", "optim.steps=2", "progress=false",
                 "vae.steps=2"]) == 0
    out = capsys.readouterr().out
    assert "trained 2 steps" in out and "policy: flow_matching" in out and "M trainable parameters" in out
    assert load_policy(tmp_path / "run" / "checkpoint.pt").kind == "flow_matching"


@pytest.mark.parametrize("kind", ["flow_matching", "diffusion"])
def test_the_action_transformer_baselines_keep_their_state_conditioning_in_the_checkpoint(tiny_dataset, tiny_config,
                                                                                        kind):
    result = train(tiny_config(policy=kind, model={"state_conditioning": "token+actions"},
                               baseline=BaselineConfig(diffusion_steps=10), optim=OptimConfig(steps=2, batch_size=8)))
    assert load_checkpoint(result.checkpoint)["deployment"]["switches"]["state_conditioning"] == "token+actions"
    (transformer,) = [m for m in load_policy(result.checkpoint).modules() if isinstance(m, ActionTransformer)]
    assert isinstance(transformer.state_to_actions, torch.nn.Linear)  # rebuilt with the switch, weights loaded
