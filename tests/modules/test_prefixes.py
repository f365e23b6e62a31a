"""The switch registries (prefixes, action encodings, memory sources, injections, state conditionings, the
transition predictor's inputs)."""
import itertools
import re

import pytest
import torch

from aed_rl import keys as K
from aed_rl.modules import AEDWorldActionModel, ActionTransformer, FlowMatchingSampler
from aed_rl.modules.injections import INJECTIONS
from aed_rl.modules.prefixes import ACTION_ENCODINGS, MEMORY_SOURCES, PREFIXES
from aed_rl.modules.state_conditioning import STATE_CONDITIONINGS
from aed_rl.modules.transition import TRANSITION_INPUTS

REGISTRIES = {"prefix": PREFIXES, "injection": INJECTIONS, "action_encoding": ACTION_ENCODINGS,
              "memory_source": MEMORY_SOURCES, "state_conditioning": STATE_CONDITIONINGS,
              "transition_inputs": TRANSITION_INPUTS}


def test_switches_are_the_registries():
    assert AEDWorldActionModel.SWITCHES == {name: tuple(registry) for name, registry in REGISTRIES.items()}
    assert ActionTransformer.SWITCHES == {"state_conditioning": tuple(STATE_CONDITIONINGS)}
    # the paper's choice first: it is every switch's default
    assert [values[0] for values in AEDWorldActionModel.SWITCHES.values()] == [
        "aed", "prefix", "tokens", "latent", "token", "paper"]


@pytest.mark.parametrize("switch", list(REGISTRIES))
def test_an_unknown_value_is_refused_naming_the_switch_and_its_values(make_model, switch):
    allowed = tuple(REGISTRIES[switch])
    with pytest.raises(ValueError, match=re.escape(f"AEDWorldActionModel: {switch}='oops'; expected one of {allowed}")):
        make_model(**{switch: "oops"})
    with pytest.raises(ValueError, match=f"{switch}=3"):
        make_model(**{switch: 3})


def test_an_unknown_state_conditioning_is_refused_by_the_baseline_too():
    with pytest.raises(ValueError, match=re.escape("ActionTransformer: state_conditioning='goal'; expected one of "
                                                   "('token', 'token+actions')")):
        ActionTransformer(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6, text_dim=12, model_dim=32,
                          layers=1, heads=2, head_dim=16, horizon=8, state_conditioning="goal")


@pytest.mark.parametrize("prefix, injection", itertools.product(PREFIXES, INJECTIONS))
def test_every_prefix_and_injection_builds_and_runs(make_model, make_batch, prefix, injection):
    model, td = make_model(prefix=prefix, injection=injection), make_batch()
    out = model(td.clone())
    assert out[K.ACTION_VELOCITY_KEY].shape == (2, 8, 4)
    has_prefix = PREFIXES[prefix].output is not None
    assert (K.CONDITIONED_EMBEDDING_KEY in out.keys(include_nested=True)) == has_prefix
    assert (K.CONDITIONED_EMBEDDING_KEY in model.out_keys) == has_prefix
    # the cross-attention modules exist exactly where there is a prefix to attend to
    assert (model.mot.action_layers[0].injection_attn is not None) == (has_prefix and injection == "cross_attention")
    noise = torch.randn(2, 8, 4)
    cached = FlowMatchingSampler(model, steps=3, cached=True).sample(td, noise)
    torch.testing.assert_close(cached, FlowMatchingSampler(model, steps=3, cached=False).sample(td, noise),
                               rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("action_encoding, memory_source", itertools.product(ACTION_ENCODINGS, MEMORY_SOURCES))
def test_every_action_encoding_and_memory_source_builds_and_runs(make_model, make_batch, action_encoding,
                                                                 memory_source):
    model, td = make_model(action_encoding=action_encoding, memory_source=memory_source), make_batch()
    assert model.history_keys == [getattr(model.keys, f) for f in ACTION_ENCODINGS[action_encoding].fields]
    with torch.no_grad():
        stages = model.prefix_stages(td)
        out = model(td.clone())
    torch.testing.assert_close(stages["e_v"], out[K.CONDITIONED_EMBEDDING_KEY])
    # what the memory reads: c_z-wide latents or the video expert's d_v-wide tokens
    width = model.video_dim if memory_source == "video_tokens" else model.latent_channels
    assert model.visual_memory.token_dim == width


@pytest.mark.parametrize("prefix", list(PREFIXES))
def test_the_prefix_reads_only_its_own_inputs(make_model, make_batch, prefix):
    """Every input a prefix does not list (its ``history_fields``) may be missing."""
    model, td = make_model(prefix=prefix), make_batch()
    for key in (K.TOKEN_IDS_KEY, K.TOKEN_MASK_KEY, K.AGGREGATED_ACTION_KEY):
        if key not in model.history_keys:
            del td[key]
    assert model(td)[K.ACTION_VELOCITY_KEY].shape == (2, 8, 4)
