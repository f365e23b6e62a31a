"""The fine-tuning critic's training: a killed run resumes with the same next batches and losses, and a
critic checkpoint of another observation layout is refused, naming what differs."""
import pytest
import torch

from aed_rl.data import MinMaxNormalizer, transition_buffer
from aed_rl.data.chunk_transitions import ChunkTransitionSampler
from aed_rl.finetuning.config import CriticConfig
from aed_rl.finetuning.critic_training import CriticMismatch, critic_loss, load_critic, train_critic
from aed_rl.trainers import CheckpointError, load_checkpoint
from tests.data.test_chunk_transitions import _dataset

LAYOUT = dict(latent_tokens=2, latent_channels=3, state_dim=3, text_tokens=1, text_dim=2, action_dim=2, chunk_steps=4,
              hidden=8, ensemble=2)


@pytest.fixture
def buffer(tmp_path):
    ds = _dataset(tmp_path, (12, 7, 9), (True, True, False))
    g = torch.Generator().manual_seed(0)
    sampler = ChunkTransitionSampler(ds, torch.randn(len(ds), 2, 3, generator=g), torch.randn(2, 1, 2, generator=g),
                                     MinMaxNormalizer(torch.zeros(3), torch.full((3,), 30.0)), chunk_steps=4,
                                     gamma=0.9)
    return transition_buffer(sampler, 4)


def _train(buffer, path, steps, **kwargs):
    torch.manual_seed(123)  # the fresh critic's initial weights
    return train_critic(critic_loss(LAYOUT, 0.7), buffer, path, layout=LAYOUT, seed=5,
                        cfg=CriticConfig(steps=steps, batch_size=4, lr=1e-2, checkpoint_every=2), **kwargs)


def test_a_killed_training_resumes_with_the_same_next_losses(buffer, tmp_path):
    whole = _train(buffer, tmp_path / "whole.pt", 6)
    _train(buffer, tmp_path / "killed.pt", 4)  # what a run killed after its step-4 checkpoint left
    torch.manual_seed(999)  # the resumed process's RNG is another's: the checkpoint's is restored
    resumed = _train(buffer, tmp_path / "killed.pt", 6)
    assert resumed["steps"] == whole["steps"] == 6
    assert resumed == pytest.approx(whole, rel=1e-6)
    a, b = (load_checkpoint(tmp_path / f"{n}.pt")["model"] for n in ("whole", "killed"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert whole["q_min"] <= whole["q_mean"] <= whole["q_max"]
    # a finished training is read back, not trained further; a next round starts from it
    assert _train(buffer, tmp_path / "whole.pt", 6)["loss_q"] == pytest.approx(whole["loss_q"])
    onward = _train(buffer, tmp_path / "next.pt", 2, start=tmp_path / "whole.pt")
    first = _train(buffer, tmp_path / "fresh.pt", 2)
    assert onward["loss_q"] != pytest.approx(first["loss_q"])


def test_a_fresh_critic_is_initialised_from_its_seed_alone():
    before = torch.get_rng_state()
    a, b, c = (critic_loss(LAYOUT, 0.7, seed=s).state_dict() for s in (3, 3, 4))
    assert torch.equal(torch.get_rng_state(), before)  # the caller's RNG untouched
    assert all(torch.equal(a[k], b[k]) for k in a)
    name = "critic_params.members.0.0.weight"
    assert not torch.equal(a[name], c[name])


def test_a_critic_of_another_layout_or_no_critic_is_refused(buffer, tmp_path):
    _train(buffer, tmp_path / "c.pt", 2)
    assert load_critic(tmp_path / "c.pt", LAYOUT)["step"] == 2
    with pytest.raises(CriticMismatch, match=r"another observation layout: chunk_steps 4 \(this run: 8\), "
                                             r"latent_tokens 2 \(this run: 6\)"):
        load_critic(tmp_path / "c.pt", LAYOUT | {"latent_tokens": 6, "chunk_steps": 8})
    torch.save({"format": "aed_rl.checkpoint", "format_version": 1, "step": 1, "model": {}}, tmp_path / "x.pt")
    with pytest.raises(CriticMismatch, match="not a chunk critic's checkpoint"):
        load_critic(tmp_path / "x.pt", LAYOUT)
    (tmp_path / "half.pt").write_bytes((tmp_path / "c.pt").read_bytes()[:100])
    with pytest.raises(CheckpointError):
        load_critic(tmp_path / "half.pt", LAYOUT)
