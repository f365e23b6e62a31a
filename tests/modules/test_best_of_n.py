"""Acting with a chunk critic: ``ChunkCritic`` (an ensemble over the observation and the executed chunk) and
``BestOfNPlanner`` (the best of N chunks sampled in one batched call)."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from aed_rl import keys as K
from aed_rl.modules import BestOfNPlanner, ChunkCritic, FlowMatchingSampler, selection_statistics
from aed_rl.modules.best_of_n import sample_candidates

# the tiny model of tests/modules/conftest.py: 4-D actions, H = 8, R = 6 latent tokens of 8 channels, 5-D state
CRITIC = dict(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=12, action_dim=4)


def _critic(chunk_steps=3, **changes):
    torch.manual_seed(0)
    return ChunkCritic(**(CRITIC | dict(chunk_steps=chunk_steps, hidden=16, ensemble=2) | changes))


def test_the_critic_scores_only_the_executed_actions_and_reads_the_history_or_the_current_latent():
    critic = _critic(chunk_steps=3)
    g = torch.Generator().manual_seed(1)
    latent, state, text = torch.randn(2, 6, 8, generator=g), torch.randn(2, 5, generator=g), torch.randn(2, 3, 12, generator=g)
    chunk = torch.randn(2, 8, 4, generator=g)
    td = TensorDict({K.CURRENT_LATENT_KEY: latent, K.STATE_KEY: state, K.INSTRUCTION_EMBEDDING_KEY: text,
                     K.ACTION_CHUNK_KEY: chunk}, batch_size=[2])
    values = critic(td)[K.CHUNK_VALUE_KEY]
    assert values.shape == (2, 2) and not torch.equal(values[:, 0], values[:, 1])  # two members, drawn apart
    later = chunk.clone()
    later[:, 3:] = 0  # the actions after the executed three do not count
    torch.testing.assert_close(critic.value(critic.read_observation(td), later), values)
    changed = chunk.clone()
    changed[:, 2] += 1  # the third executed action does
    assert not torch.allclose(critic.value(critic.read_observation(td), changed), values)
    history = TensorDict({K.HISTORY_LATENT_KEY: torch.cat([torch.zeros(2, 4, 6, 8), latent[:, None]], 1),
                          K.STATE_KEY: state, K.INSTRUCTION_EMBEDDING_KEY: text, K.ACTION_CHUNK_KEY: chunk},
                         batch_size=[2])
    torch.testing.assert_close(critic(history)[K.CHUNK_VALUE_KEY], values)  # the AED model's inputs: the last frame
    with pytest.raises(ValueError, match="the chunk has 2 actions, fewer than the chunk_steps=3"):
        critic.value(critic.read_observation(td), chunk[:, :2])
    with pytest.raises(KeyError, match="neither"):
        critic(TensorDict({K.STATE_KEY: state}, batch_size=[2]))
    with pytest.raises(ValueError, match="ensemble must be a positive int, got 0"):
        _critic(ensemble=0)


class _NegativeNorm(ChunkCritic):
    """A critic that prefers small executed actions: ``Q_e = -||a_{:n}|| + e`` (the members differ by ``e``)."""

    def value(self, observation, chunk):
        executed = chunk[..., : self.chunk_steps, :].flatten(-2).norm(dim=-1, keepdim=True)
        return -executed + torch.arange(self.ensemble, dtype=chunk.dtype)


def test_best_of_n_executes_the_candidate_the_critic_scores_highest(make_model, make_batch):
    model, td = make_model(), make_batch(batch=3)
    sampler = FlowMatchingSampler(model, steps=3)
    critic = _NegativeNorm(**CRITIC, chunk_steps=8, hidden=4, ensemble=2)
    planner = BestOfNPlanner(sampler, critic, n=6)
    torch.manual_seed(7)
    chosen = planner.sample(td)
    torch.manual_seed(7)  # the same noises: the same candidates, scored as executed (clamped to [-1, 1])
    candidates = sampler.sample_many(td, 6).clamp(-1.0, 1.0)
    norms = candidates.flatten(2).norm(dim=-1)
    assert torch.equal(planner.last_choice, norms.argmin(-1))  # the smallest chunk: the highest -||a||
    torch.testing.assert_close(chosen, candidates[torch.arange(3), norms.argmin(-1)])
    torch.testing.assert_close(planner.last_scores, -norms)  # the members' minimum
    mean = BestOfNPlanner(sampler, critic, n=6, reduction="mean")
    torch.manual_seed(7)
    mean.sample(td)
    torch.testing.assert_close(mean.last_scores, -norms + 0.5)


def test_a_margin_runs_the_best_only_where_it_beats_the_policys_own_chunk_by_more(make_model, make_batch):
    model, td = make_model(), make_batch(batch=4)
    sampler = FlowMatchingSampler(model, steps=3)
    critic = _NegativeNorm(**CRITIC, chunk_steps=8, hidden=4, ensemble=2)
    torch.manual_seed(7)
    norms = sampler.sample_many(td, 6).clamp(-1.0, 1.0).flatten(2).norm(dim=-1)  # scores: -norms
    gain = norms[:, 0] - norms.min(-1).values  # the best's score over candidate 0's
    margin = float(gain.median())  # some observations above it, some not
    anchored = BestOfNPlanner(sampler, critic, n=6, margin=margin)
    torch.manual_seed(7)
    anchored.sample(td)
    expected = torch.where(gain > margin, norms.argmin(-1), torch.zeros_like(gain, dtype=torch.long))
    assert torch.equal(anchored.last_choice, expected) and 0 < int((expected == 0).sum()) < 4
    with pytest.raises(ValueError, match="margin must be >= 0"):
        BestOfNPlanner(sampler, critic, margin=-0.1)


def test_a_temperature_draws_by_score_and_a_deterministic_exploration_takes_the_best(make_model, make_batch):
    model, td = make_model(), make_batch(batch=2)
    critic = _NegativeNorm(**CRITIC, chunk_steps=8, hidden=4, ensemble=1)
    warm = BestOfNPlanner(FlowMatchingSampler(model, steps=2), critic, n=8, temperature=100.0)
    picks = set()
    for seed in range(12):
        torch.manual_seed(seed)
        warm.sample(td)
        picks.update(warm.last_choice.tolist())
        assert warm.last_choice.shape == (2,)
    assert len(picks) > 1  # near-uniform at a temperature far above the score gaps
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # zero noise: every candidate the same chunk
        chunk = warm.sample(td)
    assert torch.equal(warm.last_choice, warm.last_scores.argmax(-1))
    torch.testing.assert_close(chunk, FlowMatchingSampler(model, steps=2).sample(td, torch.zeros(2, 8, 4)))


def test_one_candidate_is_the_samplers_own_chunk_and_bad_settings_are_refused(make_model, make_batch):
    model, td = make_model(), make_batch()
    sampler, critic = FlowMatchingSampler(model, steps=2), _critic()
    torch.manual_seed(3)
    one = BestOfNPlanner(sampler, critic, n=1).sample(td)
    torch.manual_seed(3)
    torch.testing.assert_close(one, sampler.sample(td))
    for changes, message in ((dict(n=0), "n must be a positive int"), (dict(temperature=-1.0), "temperature"),
                             (dict(reduction="max"), "reduction='max'"), (dict(noise_scale=0.0), "noise_scale")):
        with pytest.raises(ValueError, match=message):
            BestOfNPlanner(sampler, critic, **changes)
    with pytest.raises(ValueError, match="the critic scores 9 actions of 4 dimensions, the sampler's chunks are 8 x 4"):
        BestOfNPlanner(sampler, _critic(chunk_steps=9))


def test_wider_candidates_start_from_scaled_noise_but_the_policys_own(make_model, make_batch):
    model, td = make_model(), make_batch(batch=2)
    sampler = FlowMatchingSampler(model, steps=2)
    torch.manual_seed(5)
    noise = torch.randn(2, 4, 8, 4)
    torch.manual_seed(5)
    own = sample_candidates(sampler, td, 4)
    torch.testing.assert_close(own, sampler.sample_many(td, 4, noise=noise).clamp(-1, 1))  # scale 1: N(0, I)
    torch.manual_seed(5)
    wide = sample_candidates(sampler, td, 4, noise_scale=3.0)
    scaled = noise.clone()
    scaled[:, 1:] *= 3.0
    torch.testing.assert_close(wide, sampler.sample_many(td, 4, noise=scaled).clamp(-1, 1))
    torch.testing.assert_close(wide[:, 0], own[:, 0])  # candidate 0 is what n = 1 samples either way
    assert not torch.allclose(wide[:, 1:], own[:, 1:])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        same = sample_candidates(sampler, td, 4, noise_scale=3.0)
    torch.testing.assert_close(same, same[:, :1].expand_as(same))  # zero noise for every candidate
    planner = BestOfNPlanner(sampler, _critic(chunk_steps=8), n=4, noise_scale=3.0)
    torch.manual_seed(5)
    torch.testing.assert_close(planner.candidates(td)[0], wide)


def test_selection_statistics_by_hand(make_model):
    planner = BestOfNPlanner(FlowMatchingSampler(make_model(), steps=2), _critic(), n=3)
    # 2 observations, 3 candidates, 2 members. Scores (the minimum): [1, 2, 0] and [3, 1, 2]
    values = torch.tensor([[[1.0, 1.5], [2.0, 4.0], [0.0, 5.0]],    # member 0 ranks candidate 1 first, member 1 candidate 2
                           [[3.0, 3.0], [1.0, 1.0], [2.0, 2.5]]])   # both members rank candidate 0 first
    stats = selection_statistics(planner, values)
    assert stats == pytest.approx({"observations": 2, "candidates": 3, "members": 2,
                                   "changed": 0.5,                      # candidate 1, then candidate 0
                                   "gain": (1.0 + 0.0) / 2,             # 2 - 1, then 3 - 3
                                   "candidate_range": (2.0 + 2.0) / 2,  # 2 - 0, 3 - 1
                                   "member_spread": ((0.5 + 2 + 5) / 3 + (0 + 0 + 0.5) / 3) / 2,
                                   "gain_spread": ((4 - 1.5) - (2 - 1) + 0) / 2,  # members' gains 1 and 2.5, then 0 and 0
                                   "member_agreement": (1 / 2 + 2 / 2) / 2})
    anchored = BestOfNPlanner(planner.sampler, planner.critic, n=3, margin=1.5)  # 2 - 1 is not above 1.5
    assert selection_statistics(anchored, values)["changed"] == 0.0
    with pytest.raises(ValueError, match="selection_statistics values"):
        selection_statistics(planner, values[:, :2])
