"""The policy-kind registry: each kind's entry, and a kind added from outside the library by one registration."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from aed_rl.modules import ActionTransformer, AEDWorldActionModel, ChunkPolicy, FlowMatchingSampler
from aed_rl.trainers import BaselineConfig, OptimConfig, TrainConfig, load_checkpoint, load_policy, train
from aed_rl.trainers.configuration import ACTION_TRANSFORMER_SWITCHES, MODEL_SWITCHES
from aed_rl.trainers.policy_kinds import KINDS, POLICY_KINDS, FlowMatching, make_planner, register_kind


class TimeWeightedFlowMatching(FlowMatching):
    """The flow-matching network trained with the Gaussian-bump time weighting whatever ``loss.time_weighting``
    says, and sampled with twice ``model.euler_steps``: a kind of existing parts, defined outside the library."""

    name = "flow_matching_time_weighted"

    def make_loss(self, cfg, network, dims):
        return super().make_loss(cfg.replace(loss=cfg.loss.replace(time_weighting=True)), network, dims)

    def planner(self, network, model_config, dims, **options):
        return super().planner(network, model_config, dims, **{"steps": 2 * model_config["euler_steps"], **options})


@pytest.fixture
def time_weighted():
    register_kind(TimeWeightedFlowMatching)
    yield TimeWeightedFlowMatching.name
    del KINDS[TimeWeightedFlowMatching.name]


def test_each_kind_takes_its_network_classes_switches_and_only_aed_reads_the_history():
    assert POLICY_KINDS == tuple(KINDS) == ("aed", "flow_matching", "act", "diffusion")
    assert KINDS["aed"].switches is AEDWorldActionModel.SWITCHES
    assert KINDS["flow_matching"].switches is KINDS["diffusion"].switches is ActionTransformer.SWITCHES
    assert KINDS["act"].switches == {}
    assert [name for name, kind in KINDS.items() if kind.reads_history] == ["aed"]
    assert MODEL_SWITCHES == tuple(AEDWorldActionModel.SWITCHES)
    assert ACTION_TRANSFORMER_SWITCHES == {"flow_matching": ("state_conditioning",),
                                           "diffusion": ("state_conditioning",)}


def test_the_typed_switches_and_settings_of_a_config():
    cfg = TrainConfig(preset="tiny", ablation="-VC", model={"injection": "cross_attention"})
    assert dict(cfg.switches()) == cfg.model_switches() == {"prefix": "action_only", "injection": "cross_attention"}
    assert cfg.policy_settings() is None
    fm = TrainConfig(preset="tiny", policy="flow_matching", model={"state_conditioning": "token+actions"})
    assert dict(fm.switches()) == {"state_conditioning": "token+actions"}  # the saved prefix is not its switch
    assert fm.model_switches() == {"prefix": "aed", "state_conditioning": "token+actions"}  # what checkpoints save
    act = TrainConfig(preset="tiny", policy="act", baseline=BaselineConfig(act_dropout=0.2))
    assert act.policy_settings().dropout == 0.2 and dict(act.switches()) == {}
    assert TrainConfig(policy="diffusion").policy_settings().steps == 100


@pytest.mark.parametrize("model, message", [
    ({"prefix": "everything"}, r"TrainConfig.model: prefix='everything'; expected one of \("),
    ({"memory_source": "audio"}, r"TrainConfig.model: memory_source='audio'; expected one of \("),
])
def test_a_switch_value_is_refused_at_construction_naming_the_key_and_the_allowed_values(model, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(preset="tiny", model=model)
    with pytest.raises(ValueError, match=r"state_conditioning='both'; expected one of \('token', 'token\+actions'\)"):
        TrainConfig(preset="tiny", policy="diffusion", model={"state_conditioning": "both"})


def test_a_kind_registered_from_outside_trains_loads_and_acts(tiny_dataset, tiny_config, time_weighted):
    with pytest.raises(ValueError, match=rf"policy='bc'; expected one of \(.*'{time_weighted}'\)"):
        TrainConfig(policy="bc")  # the registry's kinds, the new one among them
    with pytest.raises(ValueError, match=rf"are AED's; policy='{time_weighted}' takes neither "
                                         r"\(its switches: \['state_conditioning'\]\)"):
        TrainConfig(policy=time_weighted, ablation="-MT")  # what it reads and takes: its network's, not AED's
    optim = OptimConfig(steps=3, batch_size=8, lr=1e-3)
    plain = train(tiny_config(policy="flow_matching", optim=optim, run_dir=str(tiny_dataset.path.parent / "plain")))
    result = train(tiny_config(policy=time_weighted, optim=optim))
    # the same network, windows and noise (same seed): only the time weighting of its loss differs
    assert torch.isfinite(torch.tensor(result.losses)).all() and result.losses[0] != plain.losses[0]
    assert result.parameters == plain.parameters
    state = load_checkpoint(result.checkpoint)
    assert state["deployment"]["policy"] == state["config"]["policy"] == time_weighted

    policy = load_policy(result.checkpoint)
    assert isinstance(policy, ChunkPolicy) and policy.kind == time_weighted
    assert isinstance(policy.planner, FlowMatchingSampler)
    assert policy.planner.steps == 2 * state["deployment"]["model_config"]["euler_steps"]
    assert load_policy(result.checkpoint, steps=1).planner.steps == 1  # load_policy's options still reach it
    network = policy.planner.model
    weights = state["model"]
    assert all(torch.equal(value, weights[name]) for name, value in network.state_dict().items())

    frames = torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8)
    td = TensorDict({("observation", "image"): frames, ("observation", "state"): torch.randn(2, 7),
                     "language_instruction": ["Do task 0.", "Do task 1."]}, [2])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        actions = policy(td.clone())["action"]
        again = load_policy(result.checkpoint)(td.clone())["action"]
    low, high = policy.action_low, policy.action_high
    assert actions.shape == (2, 4) and torch.equal(actions, again)
    assert ((actions >= low - 1e-5) & (actions <= high + 1e-5)).all()


def test_a_kind_name_is_registered_once(time_weighted):
    with pytest.raises(ValueError, match=f"policy kind '{time_weighted}' is already registered"):
        register_kind(TimeWeightedFlowMatching)


def test_make_planner_is_a_baselines_and_takes_only_its_planners_options():
    with pytest.raises(ValueError, match="policy='aed' deploys no ChunkPlanner"):
        make_planner("aed", None, {}, {})
    with pytest.raises(ValueError, match=r"policy='diffusion' takes no \['shift', 'steps'\]"):
        make_planner("diffusion", None, {}, {}, steps=2, shift=1.0)
    with pytest.raises(ValueError, match="unknown policy kind 'bc'"):
        make_planner("bc", None, {}, {})
