"""The DSRL ablation: the noise table is what the critic says of the chunks the frozen flow policy
integrates from its noises; SAC over it finds noises whose chunks the critic prefers; a killed training
resumes to the same actor; the planner acts with the actor's mean noise."""
import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from aed_rl.finetuning.config import NoiseActorConfig
from aed_rl.finetuning.noise_space import noise_sac_loss, noise_table, train_noise_actor, transitions
from aed_rl.modules import FlowMatchingSampler, NoisePlanner
from aed_rl.trainers import load_checkpoint
from tests.modules.conftest import _make_batch, _make_model
from tests.modules.test_best_of_n import CRITIC, _NegativeNorm

H, D_F = 8, 4  # the tiny model's chunk


@pytest.fixture
def parts():
    """The tiny flow policy's sampler, a critic preferring small executed actions and 6 observations' windows."""
    sampler = FlowMatchingSampler(_make_model(), steps=2)
    critic = _NegativeNorm(**CRITIC, chunk_steps=H, hidden=4, ensemble=2)
    windows = TensorDictReplayBuffer(storage=LazyTensorStorage(6), batch_size=3)
    windows.extend(_make_batch(batch=6))
    return sampler, critic, windows


def _table(parts, actor=None, **kw):
    sampler, critic, windows = parts
    return noise_table(sampler, critic, windows, observations=kw.pop("observations", 6), noises=kw.pop("noises", 4),
                       bound=2.0, actor=actor, **kw)


def test_the_table_holds_the_critics_value_of_the_chunk_integrated_from_each_noise(parts):
    sampler, critic, windows = parts
    torch.manual_seed(0)
    table = _table(parts, observations=5)
    assert table.batch_size == (5,) and table["noise"].shape == (5, 4, H * D_F) and table["value"].shape == (5, 4)
    assert table["noise"].abs().max() <= 2.0
    obs = _make_batch(batch=6)
    observations = critic.read_observation(obs)
    for row in range(5):
        which = (observations == table["observation"][row]).all(-1).nonzero().squeeze(-1)
        assert len(which) == 1  # every row's observation is one of the windows'
        chunks = sampler.sample_many(obs[which], 4, noise=table["noise"][row].view(1, 4, H, D_F)).clamp(-1, 1)
        expected = -chunks.flatten(2).norm(dim=-1)[0]  # the members' minimum of -||a|| + e
        torch.testing.assert_close(table["value"][row], expected, rtol=1e-4, atol=1e-5)
    sac = transitions(table)  # SAC's one-step terminal transitions, row by row
    assert sac.batch_size == (20,) and sac["next", "done"].all() and sac["next", "terminated"].all()
    torch.testing.assert_close(sac["action"][5], table["noise"][1, 1])
    torch.testing.assert_close(sac["next", "reward"][5, 0], table["value"][1, 1])
    torch.testing.assert_close(sac["next", "observation"], sac["observation"])


class _Sum(_NegativeNorm):
    """A critic that prefers large executed actions: ``Q_e = sum(a_{:n}) + e``."""

    def value(self, observation, chunk):
        return chunk[..., : self.chunk_steps, :].flatten(-2).sum(-1, keepdim=True) + torch.arange(self.ensemble)


def test_sac_finds_noises_whose_chunks_the_critic_prefers_and_a_killed_run_resumes(parts, tmp_path):
    sampler, _, windows = parts
    critic = _Sum(**CRITIC, chunk_steps=H, hidden=4, ensemble=2)
    parts = sampler, critic, windows
    cfg = NoiseActorConfig(passes=2, observations=6, noises=16, steps=100, batch_size=32, hidden=32, lr=3e-3,
                           tau=0.05)

    def fresh():
        return noise_sac_loss(critic.observation_dim, H * D_F, cfg, seed=4)

    def table(actor):
        return _table(parts, actor, noises=16)

    whole = fresh()
    result = train_noise_actor(whole, table, tmp_path / "whole.pt", cfg=cfg, seed=1)
    assert [p["steps"] for p in result["passes"]] == [100, 100]
    # the second pass's noises are the first pass's actor's: its chunks are already better than N(0, I)'s
    assert result["passes"][1]["value_mean"] > result["passes"][0]["value_mean"] + 1.0
    td = _make_batch(batch=6)
    greedy = NoisePlanner(sampler, critic, whole.actor_network).sample(td)
    torch.manual_seed(9)
    random = sampler.sample_many(td, 16).clamp(-1, 1)
    assert greedy.sum((1, 2)).mean() > random.sum((2, 3)).mean() + 5.0  # of at most 32; a sum varies by ~4

    # killed after its first pass: the resumed run ends where the whole one did
    def killed_after_first(actor):
        if actor is not None:
            raise KeyboardInterrupt
        return table(None)

    with pytest.raises(KeyboardInterrupt):
        train_noise_actor(fresh(), killed_after_first, tmp_path / "killed.pt", cfg=cfg, seed=1)
    first_pass = load_checkpoint(tmp_path / "killed.pt")["passes"][0]
    torch.manual_seed(123)  # another process's RNG: the checkpoint's is restored
    resumed = fresh()
    again = train_noise_actor(resumed, table, tmp_path / "killed.pt", cfg=cfg, seed=1)
    assert [{k: v for k, v in p.items() if k != "seconds"} for p in again["passes"]] == [
        {k: v for k, v in p.items() if k != "seconds"} for p in result["passes"]]
    assert again["passes"][0]["seconds"] == first_pass["seconds"] > 0  # as the killed run measured it
    a, b = whole.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys() and [k for k in a if not torch.equal(a[k], b[k])] == []
    with pytest.raises(ValueError, match="trained under other settings"):
        train_noise_actor(fresh(), table, tmp_path / "whole.pt", cfg=dataclasses.replace(cfg, steps=10), seed=1)


def test_the_planner_integrates_from_the_actors_mean_noise_and_refuses_another_size(parts):
    sampler, critic, _ = parts
    loss = noise_sac_loss(critic.observation_dim, H * D_F, NoiseActorConfig(hidden=8), seed=0)
    td = _make_batch(batch=2)
    dist = loss.actor_network.get_dist(TensorDict({"observation": critic.read_observation(td)}, batch_size=[2]))
    mean = dist.deterministic_sample.view(2, H, D_F)
    torch.testing.assert_close(NoisePlanner(sampler, critic, loss.actor_network).sample(td),
                               sampler.sample(td, noise=mean).clamp(-1, 1))
    stochastic = NoisePlanner(sampler, critic, loss.actor_network, greedy=False)
    assert not torch.allclose(stochastic.sample(td), stochastic.sample(td))
    other = noise_sac_loss(critic.observation_dim, 5, NoiseActorConfig(hidden=8), seed=0)
    with pytest.raises(ValueError, match=r"the actor chooses 5 noise values, .* 8 x 4 = 32"):
        NoisePlanner(sampler, critic, other.actor_network)
