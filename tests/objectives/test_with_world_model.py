"""The losses on the real AEDWorldActionModel (tiny preset): one forward, gradients where the paper says."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from aed_rl import keys as K
from aed_rl.config import get_preset
from aed_rl.modules import AEDWorldActionModel
from aed_rl.objectives import LossConfig, ablation_loss_config, make_aed_loss, total_loss

DIMS = dict(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6, vocab_size=64, text_dim=12)
B_Z, D_Z = 3, 16


def _make_model(**switches) -> AEDWorldActionModel:
    torch.manual_seed(0)
    return AEDWorldActionModel.from_config(get_preset("tiny"), transition_dim=D_Z, **DIMS, **switches)


def _make_batch(batch: int = 3, seed: int = 0) -> TensorDict:
    """Clean conditioning and targets only: the loss writes the noisy inputs."""
    cfg = get_preset("tiny")
    g = torch.Generator().manual_seed(seed)
    V, H, M, R, c = cfg.intervals, cfg.horizon, cfg.max_tokens, DIMS["latent_tokens"], DIMS["latent_channels"]
    mask = torch.rand(batch, V, M, generator=g) > 0.3
    ids = torch.randint(0, DIMS["vocab_size"], (batch, V, M), generator=g).masked_fill(~mask, DIMS["vocab_size"])
    action_pad = torch.zeros(batch, H, dtype=torch.bool)
    action_pad[0, -2:] = True
    return TensorDict(
        {
            K.HISTORY_LATENT_KEY: torch.randn(batch, V + 1, R, c, generator=g),
            K.STATE_KEY: torch.randn(batch, DIMS["state_dim"], generator=g),
            K.INSTRUCTION_EMBEDDING_KEY: torch.randn(batch, 3, DIMS["text_dim"], generator=g),
            K.TOKEN_IDS_KEY: ids,
            K.TOKEN_MASK_KEY: mask,
            K.ACTION_CHUNK_KEY: torch.randn(batch, H, DIMS["action_dim"], generator=g),
            K.ACTION_IS_PAD_KEY: action_pad,
            K.FUTURE_LATENT_KEY: torch.randn(batch, V, R, c, generator=g),
            K.FUTURE_IS_PAD_KEY: torch.zeros(batch, V, dtype=torch.bool),
            K.TRANSITION_FEATURES_KEY: torch.randn(batch, V + 1, B_Z, D_Z, generator=g),
        },
        batch_size=[batch],
    )


def _grad_norm(module: torch.nn.Module) -> float:
    return sum(p.grad.abs().sum().item() for p in module.parameters() if p.grad is not None)


def test_full_objective_one_forward_and_gradient_paths():
    model = _make_model()
    calls = []
    model.register_forward_hook(lambda *args: calls.append(1))
    loss = make_aed_loss(model, LossConfig())
    data = _make_batch()
    features = data[K.TRANSITION_FEATURES_KEY].requires_grad_()
    out = loss(data)
    assert len(calls) == 1
    assert set(loss.out_keys) <= set(out.keys())
    out["loss_transition"].backward(retain_graph=True)
    # MT alone trains G and, through the hidden states, the action expert and the dictionary
    assert _grad_norm(model.transition_predictor) > 0
    assert _grad_norm(model.action_encoder) > 0
    assert features.grad is None
    model.zero_grad()
    total_loss(out).backward()
    assert _grad_norm(model.video_head) > 0 and _grad_norm(model.action_head) > 0


@pytest.mark.parametrize("ablation, switches", [("-MT", {}), ("-VC", {"prefix": "action_only"}),
                                                ("-AED", {"prefix": "none"})])
def test_ablations_run(ablation, switches):
    model = _make_model(**switches)
    out = make_aed_loss(model, ablation_loss_config(ablation))(_make_batch())
    assert "loss_transition" not in out.keys()
    total_loss(out).backward()
    assert _grad_norm(model.transition_predictor) == 0  # G is idle without MT
