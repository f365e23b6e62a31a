"""Small factories shared by the module tests (tiny preset, synthetic TensorDicts)."""
import pytest
import torch
from tensordict import TensorDict

from aed_rl import keys as K
from aed_rl.config import get_preset
from aed_rl.modules import AEDWorldActionModel

DIMS = dict(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6, vocab_size=64, text_dim=12)


def _make_model(transition_dim=16, **switches):
    torch.manual_seed(0)
    return AEDWorldActionModel.from_config(get_preset("tiny"), transition_dim=transition_dim, **DIMS, **switches)


def _make_batch(batch=2, seed=0, cfg=None):
    cfg = cfg or get_preset("tiny")
    g = torch.Generator().manual_seed(seed)
    V, H, M, R, c = cfg.intervals, cfg.horizon, cfg.max_tokens, DIMS["latent_tokens"], DIMS["latent_channels"]
    ids = torch.randint(0, DIMS["vocab_size"], (batch, V, M), generator=g)
    mask = torch.rand(batch, V, M, generator=g) > 0.3
    return TensorDict(
        {
            K.HISTORY_LATENT_KEY: torch.randn(batch, V + 1, R, c, generator=g),
            K.NOISY_LATENT_KEY: torch.randn(batch, V, R, c, generator=g),
            K.VIDEO_TAU_KEY: torch.rand(batch, generator=g),
            K.NOISY_ACTION_KEY: torch.randn(batch, H, DIMS["action_dim"], generator=g),
            K.ACTION_TAU_KEY: torch.rand(batch, generator=g),
            K.STATE_KEY: torch.randn(batch, DIMS["state_dim"], generator=g),
            K.INSTRUCTION_EMBEDDING_KEY: torch.randn(batch, 3, DIMS["text_dim"], generator=g),
            K.TOKEN_IDS_KEY: ids.masked_fill(~mask, DIMS["vocab_size"]),
            K.TOKEN_MASK_KEY: mask,
            K.AGGREGATED_ACTION_KEY: torch.randn(batch, V, DIMS["action_dim"], generator=g),
        },
        batch_size=[batch],
    )


@pytest.fixture
def make_model():
    return _make_model


@pytest.fixture
def make_batch():
    return _make_batch
