"""The chunk critic's IQL losses on a two-chunk chain with known values: from ``o_0`` one chunk leads to ``o_1``
(return 0, bootstrap 0.5); from ``o_1`` a good chunk earns 1 and a bad one 0, both terminal. Trained to
convergence: ``Q(o_1, good) = 1``, ``Q(o_1, bad) = 0``, ``V(o_1)`` the expectile between them, and
``Q(o_0, a) = 0.5 V(o_1)``."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from aed_rl import keys as K
from aed_rl.modules import ChunkCritic, ObservationValue
from aed_rl.objectives import ChunkCriticLoss

DIMS = dict(latent_tokens=2, latent_channels=3, state_dim=2, text_tokens=1, text_dim=2, action_dim=2, chunk_steps=2)


def _observation(g, n):
    return {K.CURRENT_LATENT_KEY: torch.randn(1, 2, 3, generator=g).expand(n, -1, -1),
            K.STATE_KEY: torch.randn(1, 2, generator=g).expand(n, -1),
            K.INSTRUCTION_EMBEDDING_KEY: torch.randn(1, 1, 2, generator=g).expand(n, -1, -1)}


def _chain() -> TensorDict:
    g = torch.Generator().manual_seed(0)
    o0, o1, end = _observation(g, 3), _observation(g, 3), _observation(g, 3)
    good, bad, go = torch.ones(2, 2), -torch.ones(2, 2), torch.tensor([[1.0, -1.0], [1.0, -1.0]])
    start = {key: torch.cat([o0[key][:1], o1[key][:2]]) for key in o0}
    after = {key: torch.cat([o1[key][:1], end[key][:2]]) for key in o0}
    return TensorDict({**start, K.ACTION_CHUNK_KEY: torch.stack([go, good, bad]),
                       ("next", "reward"): torch.tensor([0.0, 1.0, 0.0]), K.CHUNK_DISCOUNT_KEY: torch.tensor([0.5, 0.0, 0.0]),
                       "next": TensorDict(after, batch_size=[3])}, batch_size=[3])


@pytest.mark.parametrize("expectile", [0.5, 0.9])
def test_the_losses_fit_the_chains_values(expectile):
    torch.manual_seed(0)
    critic = ChunkCritic(**DIMS, hidden=32, ensemble=2)
    value = ObservationValue(critic.observation_dim, hidden=32)
    loss = ChunkCriticLoss(critic, value, expectile=expectile)
    updater = SoftUpdate(loss, tau=0.1)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    batch = _chain()
    for _ in range(500):
        out = loss(batch.clone())
        optimizer.zero_grad()
        (out["loss_value"] + out["loss_q"]).backward()
        optimizer.step()
        updater.step()
    with torch.no_grad():
        observation = critic.read_observation(batch)
        q = critic.value(observation, batch[K.ACTION_CHUNK_KEY])
        v = value(observation)
    # V(o_1): the expectile of {1, 0} (equal weight): tau / (tau + (1 - tau)) = tau
    torch.testing.assert_close(q[1:], torch.tensor([[1.0, 1.0], [0.0, 0.0]]), atol=0.05, rtol=0)
    assert abs(v[1] - expectile) < 0.05 and abs(v[2] - expectile) < 0.05
    torch.testing.assert_close(q[0], torch.full((2,), 0.5 * expectile), atol=0.05, rtol=0)
    assert set(out.keys()) == {"loss_value", "loss_q", "q_mean", "q_min", "q_max", "value_mean", "td_error"}
    final = loss(batch.clone())  # the extremes of the batch's values, over the members
    torch.testing.assert_close(torch.stack([final["q_min"], final["q_max"]]), torch.stack([q.min(), q.max()]))


def test_reduction_none_and_the_loss_mask_keep_the_samples_apart():
    torch.manual_seed(0)
    critic = ChunkCritic(**DIMS, hidden=8)
    loss = ChunkCriticLoss(critic, ObservationValue(critic.observation_dim, hidden=8), reduction="none")
    batch = _chain()
    each = loss(batch.clone())
    assert each["loss_q"].shape == (3,) and each["loss_value"].shape == (3,)
    batch["shifted_valid"] = torch.tensor([True, False, True])
    masked = loss(batch.clone())
    assert masked["loss_q"][1] == 0 and torch.equal(masked["loss_q"][[0, 2]], each["loss_q"][[0, 2]])
    mean = ChunkCriticLoss(loss.critic, loss.value)
    mean_out = mean(batch.clone())
    torch.testing.assert_close(mean_out["loss_q"], each["loss_q"][[0, 2]].mean())
    with pytest.raises(ValueError, match=r"expectile must lie in \(0, 1\)"):
        ChunkCriticLoss(loss.critic, loss.value, expectile=1.0)
