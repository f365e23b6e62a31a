"""The attention primitives' inference shortcuts agree with their plain paths."""
import torch

from aed_rl.modules.attention import Attention, QueryBlock
from aed_rl.modules.visual_memory import VisualMemoryCompressor


def test_absorbed_attention_equals_plain():
    torch.manual_seed(0)
    attn = Attention(32, 4, kv_dim=8)
    x, context = torch.randn(3, 5, 32), torch.randn(3, 40, 8)
    torch.testing.assert_close(attn.absorbed(x, context), attn(x, context), rtol=1e-4, atol=1e-5)


def test_query_block_inference_mode_equals_training_path():
    torch.manual_seed(0)
    block = QueryBlock(32, 8, 4)
    assert block.absorb
    x, context = torch.randn(2, 4, 32), torch.randn(2, 30, 8)
    with torch.no_grad():
        plain = block(x, context)
    with torch.inference_mode():
        fast = block(x, context)
    torch.testing.assert_close(fast, plain, rtol=1e-4, atol=1e-5)


def test_wide_context_keeps_plain_path():
    assert not QueryBlock(32, 32, 4).absorb
    assert not QueryBlock(32, 48, 4).absorb


def test_visual_memory_inference_mode_equals_training_path():
    torch.manual_seed(0)
    memory = VisualMemoryCompressor(dim=32, token_dim=8, queries=4, heads=2, blocks=2)
    tokens = torch.randn(2, 50, 8)
    with torch.no_grad():
        plain = memory(tokens)
    with torch.inference_mode():
        fast = memory(tokens)
    torch.testing.assert_close(fast, plain, rtol=1e-4, atol=1e-5)
