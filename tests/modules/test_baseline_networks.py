"""The baselines' networks: every input conditions them, and the diffusion score network reads the flat layout."""
import re

import pytest
import torch
from tensordict import TensorDict

from aed_rl import keys as K
from aed_rl.modules import ActionTransformer, ChunkDenoiser, FlatObservation, FlowMatchingActionModel

DIMS = dict(action_dim=4, state_dim=5, latent_channels=8, latent_tokens=6, text_dim=12)
SIZES = dict(model_dim=32, layers=2, heads=2, head_dim=16, horizon=8)


def _make_inputs(batch=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({K.CURRENT_LATENT_KEY: torch.randn(batch, 6, 8, generator=g),
                       K.STATE_KEY: torch.randn(batch, 5, generator=g),
                       K.INSTRUCTION_EMBEDDING_KEY: torch.randn(batch, 3, 12, generator=g)}, batch_size=[batch])


def test_every_input_conditions_the_flow_matching_velocity_per_sample():
    torch.manual_seed(0)
    model = FlowMatchingActionModel(**DIMS, **SIZES)
    td, x, tau = _make_inputs(), torch.randn(3, 8, 4), torch.rand(3)
    base = model.action_velocity(td, x, tau)
    td.update({K.NOISY_ACTION_KEY: x, K.ACTION_TAU_KEY: tau})
    torch.testing.assert_close(model(td.clone())[K.ACTION_VELOCITY_KEY], base)  # the loss's path = the sampler's
    for key in model.condition_keys:
        changed = td.clone()
        changed[key][0] += 1.0
        out = model.action_velocity(changed, x, tau)
        assert not torch.allclose(out[0], base[0]), key  # the latents, state and instruction each reach the actions
        torch.testing.assert_close(out[1:], base[1:])  # and only their own sample's


def test_the_diffusion_score_network_reads_what_flat_observation_writes():
    torch.manual_seed(0)
    flat = FlatObservation(latent_tokens=6, latent_channels=8, state_dim=5, text_tokens=3, text_dim=12)
    transformer = ActionTransformer(**DIMS, **SIZES)
    denoiser = ChunkDenoiser(transformer, flat, num_steps=10)
    td = flat(_make_inputs())
    x, t = torch.randn(3, 8 * 4), torch.tensor([0.0, 4.0, 9.0])
    got = denoiser(torch.cat([x, td[K.FLAT_OBSERVATION_KEY], t[:, None]], dim=-1))  # DiffusionActor's layout
    expected = transformer(x.unflatten(-1, (8, 4)), t / 10, td[K.CURRENT_LATENT_KEY], td[K.STATE_KEY],
                           td[K.INSTRUCTION_EMBEDDING_KEY])
    torch.testing.assert_close(got, expected.flatten(1))


@pytest.mark.parametrize("conditioning, reads_state", [("token", False), ("token+actions", True)])
def test_the_baseline_action_tokens_read_the_state_only_where_asked(conditioning, reads_state):
    torch.manual_seed(0)
    net = ActionTransformer(**DIMS, **SIZES, state_conditioning=conditioning)
    with torch.no_grad():
        net.state_embed.weight.zero_()  # close the context-token path: only the action-token one is left
        net.state_embed.bias.zero_()
        td, x, tau = _make_inputs(), torch.randn(3, 8, 4), torch.rand(3)
        inputs = (td[K.CURRENT_LATENT_KEY], td[K.STATE_KEY], td[K.INSTRUCTION_EMBEDDING_KEY])
        a = net(x, tau, *inputs)
        b = net(x, tau, inputs[0], inputs[1] + 1.0, inputs[2])
    assert (net.state_to_actions is not None) == reads_state
    assert (not torch.allclose(a, b)) == reads_state


def test_an_unknown_state_conditioning_is_refused_with_the_valid_ones():
    with pytest.raises(ValueError, match=r"state_conditioning='actions'; expected one of \('token', 'token\+actions'\)"):
        ActionTransformer(**DIMS, **SIZES, state_conditioning="actions")


@pytest.mark.parametrize("key", [K.CURRENT_LATENT_KEY, K.STATE_KEY, K.INSTRUCTION_EMBEDDING_KEY, K.NOISY_ACTION_KEY,
                                 K.ACTION_TAU_KEY])
def test_an_input_of_another_dtype_is_refused_naming_the_key(key):
    model = FlowMatchingActionModel(**DIMS, **SIZES)
    td = _make_inputs()
    td.update({K.NOISY_ACTION_KEY: torch.randn(3, 8, 4), K.ACTION_TAU_KEY: torch.rand(3)})
    td[key] = td[key].double()
    with pytest.raises(ValueError, match=re.escape(f"{key!r}: expected dtype torch.float32, got torch.float64")):
        model(td)
