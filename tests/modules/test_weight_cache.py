"""Input-independent work cached per weights at inference (``modules/_weight_cache.py``): the visual memory's
first query self-attention and the time embedding at ``tau = 0`` give what recomputing gives, and a cached value
never outlives the weights it came from (an optimiser step, ``load_state_dict``, a dtype change, a copy)."""
import copy

import pytest
import torch

from aed_rl.modules import VisualMemoryCompressor
from aed_rl.modules.experts import TimeEmbedding


@pytest.fixture
def memory():
    torch.manual_seed(0)
    return VisualMemoryCompressor(dim=32, token_dim=8, queries=4, heads=2, blocks=2)


def _reference(memory: VisualMemoryCompressor, tokens: torch.Tensor) -> torch.Tensor:
    """Every block on the queries repeated per sample: the compressor before its first block was shared."""
    x = memory.queries.expand(tokens.shape[0], -1, -1)
    for block in memory.blocks:
        x = block.attend_context(block.attend_self(x), tokens)
    return memory.norm(x)


def test_the_memory_matches_per_sample_queries_with_and_without_gradients(memory):
    tokens = torch.randn(3, 10, 8)
    expected = _reference(memory, tokens)
    torch.testing.assert_close(memory(tokens), expected)
    with torch.inference_mode():
        first, again = memory(tokens), memory(tokens)
    torch.testing.assert_close(first, expected, rtol=1e-5, atol=1e-6)  # the absorbed cross-attention's rounding
    torch.testing.assert_close(again, first, rtol=0, atol=0)


def test_the_memory_trains_its_queries_through_the_shared_first_block(memory):
    memory(torch.randn(2, 10, 8)).square().sum().backward()
    assert memory.queries.grad is not None and memory.queries.grad.abs().sum() > 0
    assert all(p.grad is not None for p in memory.blocks[0].self_attn.parameters())


def _inference(module, *args):
    with torch.inference_mode():
        return module(*args)


def test_an_optimiser_step_refreshes_the_cached_queries(memory):
    tokens = torch.randn(2, 10, 8)
    before = _inference(memory, tokens)
    optimizer = torch.optim.SGD([memory.queries, *memory.blocks[0].self_attn.parameters()], lr=0.5)
    memory(tokens).sum().backward()
    optimizer.step()
    after = _inference(memory, tokens)
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, _reference(memory, tokens).detach(), rtol=1e-5, atol=1e-6)


def test_loaded_weights_and_a_new_dtype_refresh_the_cached_queries(memory):
    tokens = torch.randn(2, 10, 8)
    _inference(memory, tokens)
    torch.manual_seed(1)
    other = VisualMemoryCompressor(dim=32, token_dim=8, queries=4, heads=2, blocks=2)
    memory.load_state_dict(other.state_dict())
    torch.testing.assert_close(_inference(memory, tokens), _inference(other, tokens), rtol=0, atol=0)
    wide = _inference(memory.double(), tokens.double())
    assert wide.dtype == torch.float64
    torch.testing.assert_close(wide, _reference(memory, tokens.double()).detach(), rtol=1e-9, atol=1e-12)


def test_a_copied_module_caches_for_its_own_weights(memory):
    tokens = torch.randn(2, 10, 8)
    _inference(memory, tokens)
    twin = copy.deepcopy(memory)
    with torch.no_grad():
        twin.queries.add_(1.0)
    torch.testing.assert_close(_inference(twin, tokens), _reference(twin, tokens).detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(_inference(memory, tokens), _reference(memory, tokens).detach(), rtol=1e-5, atol=1e-6)


def test_the_clean_time_embedding_is_forward_at_tau_zero():
    torch.manual_seed(0)
    embedding = TimeEmbedding(16)
    emb, mod = embedding(torch.zeros(3))
    for mode in (torch.enable_grad, torch.inference_mode):
        with mode():
            got_emb, got_mod = embedding.clean(3)
        assert got_emb.shape == (3, 16) and got_mod.shape == (3, 6, 16)
        torch.testing.assert_close(got_emb, emb.detach())
        torch.testing.assert_close(got_mod, mod.detach())
    with torch.no_grad():
        embedding.to_mod[1].bias.add_(1.0)
    with torch.inference_mode():
        torch.testing.assert_close(embedding.clean(2)[1], mod.detach()[:2] + 1.0)


def test_weights_made_under_inference_mode_are_never_cached():
    # inference tensors keep no version counter: an in-place change could not be seen, so nothing is kept
    with torch.inference_mode():
        torch.manual_seed(0)
        memory = VisualMemoryCompressor(dim=32, token_dim=8, queries=4, heads=2, blocks=2)
        tokens = torch.randn(2, 10, 8)
        before = memory(tokens)
        memory.queries.add_(1.0)
        after = memory(tokens)
        assert memory.queries.is_inference() and not torch.allclose(after, before)
        torch.testing.assert_close(after, _reference(memory, tokens), rtol=1e-5, atol=1e-6)
