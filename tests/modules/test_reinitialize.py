"""``reinitialize``: every learned tensor re-drawn, each with the scale ``__init__`` gives it (issue 18, item 14)."""
from __future__ import annotations

import pytest
import torch

from aed_rl.modules import FlowMatchingActionModel, reinitialize


def _models(make_model):
    yield "aed", make_model()
    yield "aed-mlp-latent-memory", make_model(action_encoding="mlp", memory_source="latent")
    yield "flow_matching", FlowMatchingActionModel(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6,
                                                   text_dim=12, model_dim=32, layers=1, heads=2, head_dim=16, horizon=8)


def test_every_tensor_is_redrawn_at_its_init_scale(make_model):
    for label, model in _models(make_model):
        fresh = {name: param.detach().clone() for name, param in model.named_parameters()}
        with torch.no_grad():
            for param in model.parameters():
                param += 1000
        reinitialize(model)
        for name, param in model.named_parameters():
            value, init = param.detach(), fresh[name]
            assert not (value > 500).any(), f"{label}: {name} was not reset"
            if (init == init.flatten()[0]).all():  # a constant init (norm weights, biases of zeros)
                torch.testing.assert_close(value, init, msg=f"{label}: {name}")
            elif init.numel() >= 64:
                ratio = (value.std() / init.std()).item()
                assert 0.5 < ratio < 2, f"{label}: {name} re-drawn at {ratio:.2f} x its init scale"


def test_dictionary_reset_keeps_the_pad_row_zero(make_model):
    dictionary = make_model().action_encoder
    with torch.no_grad():
        dictionary.table.weight.fill_(3.0)
    reinitialize(dictionary)  # nn.Embedding's own reset draws N(0, 1) and zeroes the PAD row; the dictionary's wins
    assert (dictionary.table.weight[dictionary.pad_id] == 0).all()
    assert dictionary.table.weight[:-1].std().item() == pytest.approx(dictionary.dim**-0.5, rel=0.2)
