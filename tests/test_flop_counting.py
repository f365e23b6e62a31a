"""``benchmarks/flop_counting.py``: attention on the CPU is counted, forward and backward, by hand-computed
cases (torch's own counter gives it 0 FLOPs), and the counter still counts what torch's counts."""
import importlib
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
B, H, T_Q, T_K, D = 2, 3, 5, 7, 4


@pytest.fixture
def flop_counter(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    return importlib.import_module("flop_counting").flop_counter


def _attention(requires_grad: bool = False, mask: bool = False):
    q = torch.randn(B, H, T_Q, D, requires_grad=requires_grad)
    kv = torch.randn(B, H, T_K, D, requires_grad=requires_grad)
    allowed = torch.rand(T_Q, T_K) > 0.3 if mask else None
    return F.scaled_dot_product_attention(q, kv, kv, attn_mask=allowed)


def test_torch_alone_counts_no_cpu_attention():
    # the reason for the helper; if a later torch counts it, the helper's formulas would count it twice
    with FlopCounterMode(display=False) as counter:
        _attention()
    assert counter.get_total_flops() == 0


@pytest.mark.parametrize("mask", [False, True])
def test_the_forward_is_two_matmuls(flop_counter, mask):
    with flop_counter() as counter:
        _attention(mask=mask)
    assert counter.get_total_flops() == 2 * (2 * B * H * T_Q * T_K * D)  # q k^T and p v


def test_the_backward_is_four_matmuls_and_the_recomputed_scores(flop_counter):
    with flop_counter() as counter:
        out = _attention(requires_grad=True)
    forward = counter.get_total_flops()
    with flop_counter() as counter:
        out.sum().backward()
    # dV = p^T dO, dP = dO v^T, dQ = dS k, dK = dS^T q, and q k^T again: 5 matmuls of 2 B H T_q T_k D
    assert counter.get_total_flops() == 5 * 2 * B * H * T_Q * T_K * D
    assert forward == 2 * 2 * B * H * T_Q * T_K * D


def test_other_ops_are_counted_as_torch_counts_them(flop_counter):
    x, w = torch.randn(6, 8), torch.randn(8, 3)
    with flop_counter() as counter:
        x @ w
    assert counter.get_total_flops() == 2 * 6 * 8 * 3
