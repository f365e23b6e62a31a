"""AEDPolicy and the baselines' ChunkPolicy inside real TorchRL rollouts, on a small batched pixel env written here."""
import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, ExplorationType, InitTracker, TransformedEnv, set_exploration_type

from aed_rl import keys as K
from aed_rl.config import get_preset
from aed_rl.modules import (
    ACTPlanner,
    AEDPolicy,
    AEDWorldActionModel,
    ChunkPolicy,
    ConvVideoVAE,
    DiffusionPlanner,
    FASTActionTokenizer,
    FlatObservation,
    FlowMatchingActionModel,
    FlowMatchingSampler,
    HashingInstructionEncoder,
    HistoryActionAggregator,
    make_act_actor,
    make_diffusion_actor,
)

S, D_F, D_S = 16, 4, 5
LOW, HIGH = torch.tensor([-2.0, -1.0, 0.0, -1.0]), torch.tensor([2.0, 1.0, 1.0, 1.0])


class PointPixelEnv(EnvBase):
    """A batched point-mass env: two 16x16 views side by side, state, instruction; env b ends after lengths[b] steps."""

    def __init__(self, lengths=(5, 8)):
        super().__init__(batch_size=torch.Size([len(lengths)]))
        self.lengths = torch.tensor(lengths)
        B = self.batch_size
        self.observation_spec = Composite(
            observation=Composite(
                image=Bounded(0, 255, shape=(*B, 3, S, 2 * S), dtype=torch.uint8),
                state=Unbounded(shape=(*B, D_S)),
                shape=B,
            ),
            language_instruction=NonTensor(shape=B, example_data="reach the goal"),
            shape=B,
        )
        self.action_spec = Bounded(LOW.expand(*B, D_F), HIGH.expand(*B, D_F), shape=(*B, D_F))
        self.reward_spec = Unbounded(shape=(*B, 1))
        self.pos = torch.zeros(*B, D_S)
        self.t = torch.zeros(*B, dtype=torch.long)

    def _obs(self):
        image = torch.zeros(*self.batch_size, 3, S, 2 * S, dtype=torch.uint8)
        xy = ((self.pos[:, :2].clamp(-1, 1) + 1) * (S - 1) / 2).long()
        for b in range(self.batch_size[0]):
            image[b, :, xy[b, 0], xy[b, 1]] = 255
            image[b, :, xy[b, 1], S + xy[b, 0]] = 255
        return {
            ("observation", "image"): image,
            ("observation", "state"): self.pos.clone(),
            "language_instruction": ["reach the goal", "push the block"][: self.batch_size[0]],
        }

    def _reset(self, tensordict):
        mask = torch.ones(self.batch_size, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(self.batch_size)
        self.pos[mask] = 0.0
        self.t[mask] = 0
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict({**self._obs(), "done": done, "terminated": done.clone()}, self.batch_size)

    def _step(self, tensordict):
        action = tensordict["action"]
        self.pos[:, :D_F] += 0.05 * action
        self.t += 1
        done = (self.t >= self.lengths)[:, None]
        return TensorDict(
            {**self._obs(), "reward": -self.pos.norm(dim=-1, keepdim=True), "done": done, "terminated": done.clone()},
            self.batch_size,
        )

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def _make_policy(execute_steps=3, cfg=None, **switches):
    torch.manual_seed(0)
    cfg = get_preset("tiny") if cfg is None else cfg
    vae = ConvVideoVAE(S, latent_channels=8, width=16, stages=2)
    tokenizer = FASTActionTokenizer.fit(torch.rand(400, D_F) * 2 - 1, vocab_size=64, max_tokens=cfg.max_tokens)
    model = AEDWorldActionModel.from_config(cfg, action_dim=D_F, state_dim=D_S, latent_channels=8,
                                            latent_tokens=vae.latent_tokens(), vocab_size=tokenizer.vocab_size,
                                            text_dim=16, **switches)
    return AEDPolicy(
        model, vae=vae, tokenizer=tokenizer, aggregator=HistoryActionAggregator([True, True, True, False], cfg.intervals),
        instruction_encoder=HashingInstructionEncoder(embed_dim=16), history=cfg.history,
        execute_steps=execute_steps, steps=2, action_low=LOW, action_high=HIGH,
    )


def _expected_plan_steps(length, total, n):
    out, t = [], 0
    for _ in range(total):
        out.append(t % n)
        t = t + 1 if t + 1 < length else 0  # the env resets after `length` steps
    return out


def test_rollout_replans_every_n_and_resets_at_episode_boundaries():
    env = TransformedEnv(PointPixelEnv(lengths=(5, 8)), InitTracker())
    policy = _make_policy(execute_steps=3)
    rollout = env.rollout(14, policy, break_when_any_done=False)
    assert rollout.batch_size == (2, 14)
    plan_step = rollout[K.PLAN_STEP_KEY]
    for b, length in enumerate((5, 8)):
        assert plan_step[b].tolist() == _expected_plan_steps(length, 14, 3)
    # env actions stay inside the bounds; the recorded history is the executed actions, normalised
    action = rollout["action"]
    assert ((action >= LOW - 1e-6) & (action <= HIGH + 1e-6)).all()
    normalised = (action - LOW) / (HIGH - LOW) * 2 - 1
    history = rollout[K.HISTORY_ACTION_KEY]
    is_init = rollout["is_init"].squeeze(-1)
    H_h = history.shape[-2]
    for b in range(2):
        start = 0
        for t in range(14):
            if is_init[b, t]:
                start = t
            assert (history[b, t] == 0).sum() >= (H_h - (t - start)) * D_F  # zero-padded at episode start
            seen = t - start
            if seen:
                torch.testing.assert_close(history[b, t, H_h - seen:], normalised[b, start:t], atol=1e-5, rtol=1e-5)
    assert is_init[0].nonzero().flatten().tolist() == [0, 5, 10]


def test_history_frames_at_episode_start_repeat_the_current_frame():
    env = TransformedEnv(PointPixelEnv(lengths=(4, 4)), InitTracker())
    policy = _make_policy(execute_steps=2)
    td = env.reset()
    policy(td)
    latent = policy.vae.encode(td["observation", "image"])
    torch.testing.assert_close(policy._latents, latent[:, None].expand_as(policy._latents))


def test_unbatched_env_and_precomputed_instruction_embedding():
    policy = _make_policy(execute_steps=2)
    td = PointPixelEnv(lengths=(3,)).reset()[0]
    td.set(K.INSTRUCTION_EMBEDDING_KEY, torch.randn(4, 16))
    out = policy(td)
    assert out["action"].shape == (D_F,) and out[K.PLAN_STEP_KEY].shape == ()


def test_env_actions_undo_the_min_max_scaling_and_normalised_actions_invert_it():
    policy = _make_policy()
    # LOW = (-2, -1, 0, -1), HIGH = (2, 1, 1, 1): -1 is the low bound, 1 the high one, 0 the middle
    normalised = torch.tensor([[-1.0, 1.0, 0.0, 0.5]])
    assert torch.allclose(policy.env_actions(normalised), torch.tensor([[-2.0, 1.0, 0.5, 0.5]]))
    assert torch.allclose(policy.normalised_actions(policy.env_actions(normalised)), normalised)


def test_bad_construction():
    policy = _make_policy()
    with pytest.raises(ValueError, match="tokenizer is required"):
        AEDPolicy(policy.model, vae=policy.vae, aggregator=policy.aggregator, action_low=LOW, action_high=HIGH,
                  instruction_encoder=policy.instruction_encoder, history=8)
    with pytest.raises(ValueError, match=r"action_low/action_high: expected shape \[4\]"):
        AEDPolicy(policy.model, vae=policy.vae, aggregator=policy.aggregator, tokenizer=policy.tokenizer,
                  action_low=LOW[:3], action_high=HIGH, instruction_encoder=policy.instruction_encoder, history=8,
                  execute_steps=2)
    with pytest.raises(ValueError, match="missing image key"):
        policy(TensorDict({}, []))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # TorchRL's own weight-updater deprecations
def test_collector_batches_keep_replanning_across_resets():
    from torchrl.collectors import Collector

    policy = _make_policy(execute_steps=3)
    collector = Collector(lambda: TransformedEnv(PointPixelEnv(lengths=(5, 8)), InitTracker()), policy,
                          frames_per_batch=20, total_frames=40)
    try:
        for batch in collector:
            plan_step, is_init = batch[K.PLAN_STEP_KEY], batch["is_init"].squeeze(-1)
            assert (plan_step[is_init] == 0).all()
            # between episode starts the chunk index cycles 0, 1, 2, 0, ...
            for b in range(2):
                for t in range(1, batch.shape[1]):
                    if not is_init[b, t]:
                        assert plan_step[b, t] == (plan_step[b, t - 1] + 1) % 3
    finally:
        collector.shutdown()


@pytest.mark.parametrize("switches", [dict(prefix="none"), dict(action_encoding="mlp"), dict(prefix="vision_only"),
                                      dict(injection="cross_attention")])
def test_ablated_models_roll_out(switches):
    policy = _make_policy(execute_steps=2, **switches)
    if policy.model.action_encoder is None or policy.model.action_encoding == "mlp":
        policy.tokenizer = None  # not needed: no dictionary lookup
    rollout = TransformedEnv(PointPixelEnv(lengths=(3, 4)), InitTracker()).rollout(6, policy, break_when_any_done=False)
    assert rollout["action"].shape == (2, 6, D_F) and torch.isfinite(rollout["action"]).all()


def test_tok_agg_policy_tokenizes_interval_chunks_and_rolls_out():
    policy = _make_policy(execute_steps=2)
    k = policy.interval
    chunks = FASTActionTokenizer.fit(torch.rand(400, k, D_F) * 2 - 1, vocab_size=64, max_tokens=8)
    policy = AEDPolicy(policy.model, vae=policy.vae, tokenizer=chunks,
                       aggregator=HistoryActionAggregator([True, True, True, False], policy.model.intervals,
                                                          mode="tok_agg"),
                       instruction_encoder=policy.instruction_encoder, history=policy.history, execute_steps=2,
                       steps=2, action_low=LOW, action_high=HIGH)
    actions = torch.rand(3, policy.history, D_F) * 2 - 1
    ids, mask = chunks.encode(actions.reshape(3, policy.model.intervals, k, D_F))
    online = policy.history_inputs(actions)
    assert torch.equal(online[K.TOKEN_IDS_KEY], ids) and torch.equal(online[K.TOKEN_MASK_KEY], mask)
    rollout = TransformedEnv(PointPixelEnv(lengths=(3, 4)), InitTracker()).rollout(5, policy, break_when_any_done=False)
    assert torch.isfinite(rollout["action"]).all()


def test_an_aggregator_that_does_not_fit_the_tokenizer_or_encoding_is_refused():
    policy = _make_policy()
    tok_agg = HistoryActionAggregator([True, True, True, False], policy.model.intervals, mode="tok_agg")
    common = dict(vae=policy.vae, aggregator=tok_agg, instruction_encoder=policy.instruction_encoder,
                  history=policy.history, execute_steps=2, action_low=LOW, action_high=HIGH)
    with pytest.raises(ValueError, match=r"fitted on T=1 \('tok_agg' needs T = k = 2"):
        AEDPolicy(policy.model, tokenizer=policy.tokenizer, **common)
    mlp = _make_policy(action_encoding="mlp").model
    with pytest.raises(ValueError, match="MLP encoding reads the aggregated endpoints"):
        AEDPolicy(mlp, **common)


def _make_chunk_policy(kind, execute_steps=3):
    """A baseline's planner (tiny, untrained) in a ChunkPolicy; hashing instructions: T_c = 16, d_c = 16."""
    torch.manual_seed(0)
    vae = ConvVideoVAE(S, latent_channels=8, width=16, stages=2)
    sizes = dict(action_dim=D_F, state_dim=D_S, latent_channels=8, latent_tokens=vae.latent_tokens(), text_dim=16,
                 model_dim=32, layers=1, heads=2, head_dim=16, horizon=8)
    flat = FlatObservation(latent_tokens=vae.latent_tokens(), latent_channels=8, state_dim=D_S, text_tokens=16,
                           text_dim=16)
    planner = {
        "flow_matching": lambda: FlowMatchingSampler(FlowMatchingActionModel(**sizes), steps=2, cached=False),
        "act": lambda: ACTPlanner(make_act_actor(observation_dim=flat.dim, action_dim=D_F, horizon=8, model_dim=32,
                                                 heads=2, layers=1), flat),
        "diffusion": lambda: DiffusionPlanner(make_diffusion_actor(observation=flat, num_steps=5, **sizes), flat),
    }[kind]()
    return ChunkPolicy(planner, vae=vae, instruction_encoder=HashingInstructionEncoder(embed_dim=16),
                       execute_steps=execute_steps, action_low=LOW, action_high=HIGH)


@pytest.mark.parametrize("kind", ["flow_matching", "act", "diffusion"])
def test_baseline_chunk_policies_replan_every_n_and_reset_at_episode_boundaries(kind):
    policy = _make_chunk_policy(kind, execute_steps=3)
    assert not policy.planner.training  # ACT's dropout is off when it plans
    rollout = TransformedEnv(PointPixelEnv(lengths=(5, 8)), InitTracker()).rollout(14, policy, break_when_any_done=False)
    for b, length in enumerate((5, 8)):
        assert rollout[K.PLAN_STEP_KEY][b].tolist() == _expected_plan_steps(length, 14, 3)
    action = rollout["action"]
    assert torch.isfinite(action).all() and ((action >= LOW - 1e-6) & (action <= HIGH + 1e-6)).all()
    assert K.HISTORY_ACTION_KEY not in rollout.keys(True)  # no history: that is AED's


def test_act_plans_at_the_prior_mean_and_diffusion_samples_its_chunk():
    obs = PointPixelEnv(lengths=(3, 3)).reset()
    for kind, same in (("act", True), ("diffusion", False)):
        policy = _make_chunk_policy(kind)
        first = policy(obs.clone())["action"]
        policy.reset()
        # ACT: z = 0 and no dropout, the same chunk again; diffusion: a fresh DDPM chain from fresh noise
        assert torch.allclose(first, policy(obs.clone())["action"]) is same


def _make_any_policy(kind, execute_steps=3):
    return _make_policy(execute_steps=execute_steps) if kind == "aed" else _make_chunk_policy(kind, execute_steps)


@pytest.mark.parametrize("kind", ["aed", "flow_matching"])
def test_an_auto_reset_without_init_tracker_is_refused(kind):
    policy = _make_any_policy(kind)
    # env 0 auto-resets after 2 steps; without is_init the policy would go on with the old chunk and history
    with pytest.raises(ValueError, match=r"missing 'is_init' after the first step.*InitTracker"):
        PointPixelEnv(lengths=(2, 3)).rollout(5, policy, break_when_any_done=False)
    policy.reset()
    rollout = TransformedEnv(PointPixelEnv(lengths=(2, 3)), InitTracker()).rollout(5, policy, break_when_any_done=False)
    assert rollout[K.PLAN_STEP_KEY][0].tolist() == _expected_plan_steps(2, 5, 3)


@pytest.mark.parametrize("kind", ["aed", "flow_matching", "diffusion"])
def test_deterministic_exploration_gives_the_same_actions_whatever_the_seed(kind):
    policy = _make_any_policy(kind)
    obs = TransformedEnv(PointPixelEnv(lengths=(3, 3)), InitTracker()).reset()

    def act(seed, mode):
        policy.reset()
        torch.manual_seed(seed)
        with set_exploration_type(mode):
            return policy(obs.clone())["action"]

    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        assert torch.equal(act(0, mode), act(1, mode)), mode
    assert not torch.allclose(act(0, ExplorationType.RANDOM), act(1, ExplorationType.RANDOM))


def test_deterministic_sampler_starts_from_zero_noise():
    policy = _make_policy()
    td = TransformedEnv(PointPixelEnv(lengths=(3, 3)), InitTracker()).reset()
    policy(td)
    inputs = policy._inputs(td, torch.arange(2), 2)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chunk = policy.sampler.sample(inputs)
    torch.testing.assert_close(chunk, policy.sampler.sample(inputs, torch.zeros_like(chunk)))


# -- frames on request ----------------------------------------------------------------------------------
def _frames_replans_read(n, history, k, steps):
    """Brute force: the episode steps ``< steps`` whose frame some replan ``r = 0, n, 2n, ...`` reads
    (``r, r - k, ..., r - history``, clipped at the episode start)."""
    read = {max(r - lag, 0) for r in range(0, steps + history, n) for lag in range(0, history + 1, k)}
    return sorted(t for t in read if t < steps)


def _read_steps(policy, steps):
    return policy.reads_frame(torch.arange(steps)).nonzero().flatten().tolist()


@pytest.mark.parametrize("n, expected_every", [(10, 2), (8, 4), (7, 1), (12, 4)])
def test_aed_reads_the_frames_its_replans_sample_at_the_papers_sizes(n, expected_every):
    cfg = dataclasses.replace(get_preset("tiny"), intervals=8, history=32, horizon=32)  # k = 4
    policy = _make_policy(execute_steps=n, cfg=cfg)
    assert policy.interval == 4
    assert _read_steps(policy, 60) == _frames_replans_read(n, 32, 4, 60) == list(range(0, 60, expected_every))


def test_a_chunk_baseline_reads_only_its_replanning_frames():
    policy = _make_chunk_policy("flow_matching", execute_steps=3)
    assert _read_steps(policy, 10) == [0, 3, 6, 9]
    aed = _make_policy(execute_steps=4)  # H_h = 8, k = 2
    assert _read_steps(aed, 12) == _frames_replans_read(4, 8, 2, 12) == [0, 2, 4, 6, 8, 10]


@pytest.mark.parametrize("kind", ["aed", "flow_matching"])
def test_only_steps_that_read_a_frame_encode_and_the_actions_stay_those_of_every_frame(kind):
    env = TransformedEnv(PointPixelEnv(lengths=(5, 8)), InitTracker())  # renders every frame, writes no flag
    policy = _make_any_policy(kind, execute_steps=4)
    encoded = []
    encode = policy.vae.encode
    policy.vae.encode = lambda frames: (encoded.append(frames.shape[0]), encode(frames))[1]
    torch.manual_seed(0)
    rollout = env.rollout(14, policy, break_when_any_done=False)
    is_init = rollout["is_init"].squeeze(-1)
    steps = torch.zeros(2, 14, dtype=torch.long)  # episode step of each observation
    for t in range(1, 14):
        steps[:, t] = torch.where(is_init[:, t], 0, steps[:, t - 1] + 1)
    reads = policy.reads_frame(steps)
    # this env renders every frame: a step where some env reads encodes the batch, as before; others nothing
    assert encoded == [2] * int(reads.any(0).sum()) and len(encoded) < 14
    assert torch.equal(rollout[K.FRAME_REQUEST_KEY], policy.reads_frame(steps + 1))  # the next step's frame
    # today's policy: every frame encoded
    policy.vae.encode = encode
    policy.reads_frame = lambda t: torch.ones(t.shape, dtype=torch.bool)
    policy.reset()
    torch.manual_seed(0)
    assert torch.equal(env.rollout(14, policy, break_when_any_done=False)["action"], rollout["action"])


def test_a_frame_the_policy_reads_but_the_env_did_not_render_is_refused():
    policy = _make_policy(execute_steps=4)
    td = TransformedEnv(PointPixelEnv(lengths=(5, 5)), InitTracker()).reset()
    policy(td.clone())  # the first frames; the request for step 1 is False (k = 2)
    td.set("is_init", torch.zeros(2, 1, dtype=torch.bool))
    td.set(K.FRAME_RENDERED_KEY, torch.tensor([True, False]))
    policy(td.clone())  # step 1: not read, so an unrendered frame is fine
    with pytest.raises(ValueError, match=r"env\(s\) \[1\] did not render the frame the policy reads"):
        policy(td.clone())  # step 2 is read


@pytest.mark.parametrize("kind", ["aed", "flow_matching"])
def test_a_latent_the_policy_did_not_encode_never_reaches_the_model(kind):
    policy = _make_any_policy(kind, execute_steps=4)
    policy.reads_frame = lambda t: t == 0  # a schedule that forgets the frames of the replans after the first
    env = TransformedEnv(PointPixelEnv(lengths=(9, 9)), InitTracker())
    with pytest.raises(RuntimeError, match="a replan reads a frame the policy did not encode"):
        env.rollout(6, policy)


def test_an_aed_policy_acts_with_the_best_of_n_chunks_of_a_critic():
    """The planner swapped for a :class:`~aed_rl.modules.BestOfNPlanner`: the policy rolls out executing the
    chunk its critic chose among 4 per replan, on the inputs the AED model reads."""
    from aed_rl.modules import BestOfNPlanner, ChunkCritic

    policy = _make_policy(execute_steps=3)
    model = policy.planner.model
    critic = ChunkCritic(latent_tokens=model.latent_tokens, latent_channels=8, state_dim=D_S, text_tokens=16,
                         text_dim=16, action_dim=D_F, chunk_steps=3, hidden=16)
    policy.planner = BestOfNPlanner(policy.planner, critic, n=4)
    rollout = TransformedEnv(PointPixelEnv(lengths=(5, 8)), InitTracker()).rollout(7, policy, break_when_any_done=False)
    assert rollout["action"].shape == (2, 7, D_F)
    assert policy.planner.last_scores.shape[1] == 4 and policy.planner.last_choice.max() < 4
