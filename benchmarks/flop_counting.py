"""A FLOP counter that counts attention on the CPU too.

``torch.utils.flop_counter.FlopCounterMode`` (torch 2.13) has formulas for the CUDA attention kernels
(flash, memory-efficient, cuDNN) but none for ``aten._scaled_dot_product_flash_attention_for_cpu``, the kernel
``F.scaled_dot_product_attention`` runs on a CPU, nor for its backward: every attention of a model on the
CPU counts 0 FLOPs. (On the ``meta`` device SDPA falls back to matmuls, which are counted.) The figures of
``bench_inference.py`` and ``bench_training.py`` before this counter left all attention out.

:func:`flop_counter` is ``FlopCounterMode`` with the CPU kernels given torch's own SDPA formulas
(``4 B h T_q T_k d`` forward; the backward's ``8 B h T_q T_k d`` plus the recomputed scores). Its module
tracker is left out: it compares modules with ``==`` and fails on the ``TensorDictParams`` of TorchRL's
losses, and the total does not need it.
"""
from __future__ import annotations

import torch
from torch.utils import flop_counter as fc

__all__ = ["CPU_ATTENTION_FORMULAS", "flop_counter"]

aten = torch.ops.aten



def _attention(query, key, value, *args, out_shape=None, **kwargs) -> int:
    """The forward kernel ``(query, key, value, ...)``, shapes ``[B, h, T, d]``."""
    return fc.sdpa_flop_count(query, key, value)


def _attention_backward(grad_out, query, key, value, *args, out_shape=None, **kwargs) -> int:
    """The backward kernel ``(grad_out, query, key, value, ...)``."""
    return fc.sdpa_backward_flop_count(grad_out, query, key, value)


#: The CPU SDPA kernels and torch's own formulas for them (their arguments in the CUDA kernels' order).
CPU_ATTENTION_FORMULAS = {
    aten._scaled_dot_product_flash_attention_for_cpu: _attention,
    aten._scaled_dot_product_flash_attention_for_cpu_backward: _attention_backward,
}


class _NoModuleTracking:
    """Stands in for ``FlopCounterMode``'s module tracker (see the module docstring)."""

    parents = {"Global"}

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def flop_counter() -> fc.FlopCounterMode:
    """A silent ``FlopCounterMode`` that also counts the CPU attention kernels; read ``get_total_flops()``."""
    counter = fc.FlopCounterMode(display=False, custom_mapping=CPU_ATTENTION_FORMULAS)
    counter.mod_tracker = _NoModuleTracking()
    return counter
