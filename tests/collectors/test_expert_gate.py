"""ExpertLabeller and ExpertGate: labels every n steps that leave the episode untouched, and the learner's or
the expert's chunk executed as the gate's mode says."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv

from aed_rl import keys
from aed_rl.collectors import BatchedEnv, EpisodeStart, ExpertGate, ExpertLabeller, batched_rollouts, make_env, make_expert
from aed_rl.modules import ChunkPolicy, ConvVideoVAE, FlowMatchingActionModel, FlowMatchingSampler, HashingInstructionEncoder

pytestmark = pytest.mark.render

TASK, H, N = "reach-v3", 8, 4
KEYS = [keys.ACTION_KEY, keys.STATE_KEY, keys.EXPERT_CHUNK_KEY, keys.EXPERT_CHUNK_VALID_KEY, keys.EXPERT_ACTED_KEY,
        keys.LEARNER_ACTION_KEY, keys.DISAGREEMENT_KEY, keys.PLAN_STEP_KEY, ("next", keys.SUCCESS_KEY)]


def _learner():
    """An untrained flow-matching chunk policy (``H = 8``, ``n = 4``) for Meta-World's 4-D actions."""
    torch.manual_seed(0)
    vae = ConvVideoVAE(16, latent_channels=8, width=16, stages=2).freeze()
    model = FlowMatchingActionModel(action_dim=4, state_dim=7, latent_channels=8, latent_tokens=vae.latent_tokens(32),
                                    text_dim=16, model_dim=32, layers=1, heads=2, head_dim=16, horizon=H)
    return ChunkPolicy(FlowMatchingSampler(model, steps=2, cached=False), vae=vae, execute_steps=N,
                       instruction_encoder=HashingInstructionEncoder(embed_dim=16),
                       action_low=-torch.ones(4), action_high=torch.ones(4))


def _rollouts(gate, seeds=(0, 1, 2), every=N, max_steps=60, slots=2):
    make = lambda: TransformedEnv(make_env(TASK, image_size=16), ExpertLabeller(make_expert(TASK), H, every))
    env = TransformedEnv(BatchedEnv(make, slots, [EpisodeStart(s, key=s) for s in seeds], max_steps=max_steps),
                         InitTracker())
    try:
        with torch.no_grad():
            return {end.episode.key: end for end in batched_rollouts(env, gate, lambda e: KEYS)}
    finally:
        env.close()


def test_the_labeller_labels_every_n_steps_and_leaves_the_episode_untouched():
    def actions(steps, seed=0):
        return torch.rand(steps, 4, generator=torch.Generator().manual_seed(seed)) * 2 - 1

    plain = make_env(TASK, image_size=16, seed=3)
    labelled = TransformedEnv(make_env(TASK, image_size=16, seed=3), ExpertLabeller(make_expert(TASK), H, 3))
    a, b = plain.reset(), labelled.reset()
    valid = [bool(b[keys.EXPERT_CHUNK_VALID_KEY].all())]
    for action in actions(10):
        a = plain.step(TensorDict({keys.ACTION_KEY: action}))["next"]
        b = labelled.step(TensorDict({keys.ACTION_KEY: action}))["next"]
        for key in (keys.STATE_KEY, keys.IMAGE_KEY, keys.SIMULATOR_STATE_KEY, "reward"):
            assert torch.equal(a[key], b[key]), key
        valid.append(bool(b[keys.EXPERT_CHUNK_VALID_KEY].any()))
        assert int(b[keys.EXPERT_LABEL_STEPS_KEY]) == (H if valid[-1] else 0)
    assert valid == [t % 3 == 0 for t in range(11)]
    plain.close(), labelled.close()
    with pytest.raises(ValueError, match="every must be a positive int"):
        ExpertLabeller(make_expert(TASK), H, 0)


def test_the_learner_mode_executes_the_learner_and_measures_its_disagreement():
    ends = _rollouts(ExpertGate(_learner(), mode="learner"))
    assert sorted(ends) == [0, 1, 2]
    for end in ends.values():
        r = end.rollout
        assert end.error is None and not r[keys.EXPERT_ACTED_KEY].any()
        torch.testing.assert_close(r[keys.LEARNER_ACTION_KEY], r[keys.ACTION_KEY])
        # by hand: each step against the expert chunk labelled where its chunk was planned
        t = torch.arange(r.shape[0])
        replan = t - r[keys.PLAN_STEP_KEY]
        expert = r[keys.EXPERT_CHUNK_KEY][replan, r[keys.PLAN_STEP_KEY]]
        covered = r[keys.EXPERT_CHUNK_VALID_KEY][replan, r[keys.PLAN_STEP_KEY]]
        distance = torch.linalg.vector_norm(r[keys.ACTION_KEY] - expert, dim=-1)
        torch.testing.assert_close(r[keys.DISAGREEMENT_KEY][covered], distance[covered])
        assert r[keys.DISAGREEMENT_KEY][~covered].isnan().all()


def test_the_expert_taking_over_every_chunk_executes_the_experts_own_actions_and_solves_the_task():
    for gate in (ExpertGate(_learner(), mode="hg", threshold=0.0), ExpertGate(_learner(), mode="dagger", beta=1.0)):
        ends = _rollouts(gate, max_steps=150)
        for end in ends.values():
            r = end.rollout
            assert r[keys.EXPERT_ACTED_KEY].all() and bool(r["next", keys.SUCCESS_KEY].any())
            replan = torch.arange(r.shape[0]) - r[keys.PLAN_STEP_KEY]
            expert = r[keys.EXPERT_CHUNK_KEY][replan, r[keys.PLAN_STEP_KEY]]
            torch.testing.assert_close(r[keys.ACTION_KEY], expert)  # through the plan's normalisation, to rounding


def test_dagger_mixes_whole_chunks_and_hg_takes_over_where_the_learner_disagrees():
    ends = _rollouts(ExpertGate(_learner(), mode="dagger", beta=0.5), seeds=range(4))
    acted = torch.cat([end.rollout[keys.EXPERT_ACTED_KEY] for end in ends.values()])
    assert 0 < float(acted.float().mean()) < 1
    for end in ends.values():  # one decision per chunk
        r = end.rollout
        replan = torch.arange(r.shape[0]) - r[keys.PLAN_STEP_KEY]
        assert torch.equal(r[keys.EXPERT_ACTED_KEY], r[keys.EXPERT_ACTED_KEY][replan])
    # hg: an untrained learner disagrees by about 1; a threshold above every disagreement never takes over
    ends = _rollouts(ExpertGate(_learner(), mode="hg", threshold=10.0))
    assert not any(end.rollout[keys.EXPERT_ACTED_KEY].any() for end in ends.values())


def test_labels_out_of_step_with_the_replanning_fail_the_episodes_with_the_fix():
    ends = _rollouts(ExpertGate(_learner(), mode="learner"), every=3)
    assert all("label every 4 steps (ExpertLabeller(every=4))" in end.error for end in ends.values())
    with pytest.raises(ValueError, match="mode="):
        ExpertGate(_learner(), mode="always")
    with pytest.raises(ValueError, match="beta"):
        ExpertGate(_learner(), mode="dagger", beta=2.0)


def test_the_gate_and_a_labelled_batched_env_run_under_torchrls_collector():
    from torchrl.collectors import Collector

    make = lambda: TransformedEnv(make_env(TASK, image_size=16, max_steps=10), ExpertLabeller(make_expert(TASK), H, N))
    env = TransformedEnv(BatchedEnv(make, 2), InitTracker())  # no queue: slots reset forever
    collector = Collector(env, ExpertGate(_learner(), mode="hg", threshold=0.0), frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == torch.Size([2, 12])
    assert batch[keys.EXPERT_ACTED_KEY].all()  # every chunk the expert's, across the auto-reset at step 10
    replan = batch[keys.PLAN_STEP_KEY] == 0
    assert batch[keys.EXPERT_CHUNK_VALID_KEY][..., 0][replan].all()
    expert = batch[keys.EXPERT_CHUNK_KEY][..., 0, :][replan]
    torch.testing.assert_close(batch[keys.ACTION_KEY][replan], expert)
