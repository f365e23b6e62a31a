"""Multi-process data-parallel training on ``torch.distributed`` (launched by ``torchrun``).

``torchrun --nproc-per-node 2 -m aed_rl.cli train --config ...`` sets
``RANK``/``WORLD_SIZE``/``MASTER_ADDR``; :func:`init_distributed` joins the
group (gloo on CPU, nccl on GPU). The loss module is wrapped in
``DistributedDataParallel`` (gradients averaged across processes in
``backward``), and :func:`make_distributed_optimizer` optionally shards
AdamW's state with ``ZeroRedundancyOptimizer`` (the paper's ZeRO-1). Sharding the parameters and gradients
too is FSDP2's job (:mod:`~aed_rl.trainers.sharding`, ``TrainConfig.fsdp``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterable

import torch
import torch.distributed as dist
from torch.distributed.optim import ZeroRedundancyOptimizer
from torch.nn.parallel import DistributedDataParallel

from aed_rl.trainers.schedule import make_optimizer

__all__ = ["DistInfo", "init_distributed", "process_device", "wrap_ddp", "make_distributed_optimizer", "barrier"]


@dataclass(frozen=True)
class DistInfo:
    """This process's place: ``rank`` in ``[0, world_size)``; ``world_size == 1`` = not distributed."""

    rank: int = 0
    world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(backend: str | None = None) -> DistInfo:
    """Join the process group that ``torchrun``'s environment describes (no-op without ``WORLD_SIZE > 1``)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistInfo()
    if not dist.is_initialized():
        backend = backend or ("nccl" if torch.cuda.is_available() else "gloo")
        dist.init_process_group(backend)
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size())


def process_device(device: torch.device, info: DistInfo) -> torch.device:
    """This process's device: under ``torchrun`` on GPUs, ``cuda:LOCAL_RANK`` (one GPU per process, made current);
    otherwise ``device`` itself."""
    if device.type != "cuda" or not info.enabled or device.index is not None:
        return device
    local = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    torch.cuda.set_device(local)
    return local


def barrier(info: DistInfo) -> None:
    """Wait for every process (no-op when not distributed)."""
    if info.enabled:
        dist.barrier()


def wrap_ddp(module: torch.nn.Module, info: DistInfo) -> torch.nn.Module:
    """``DistributedDataParallel(module)`` when distributed, else ``module``.

    ``static_graph``: the AED loss reaches the MT predictor's parameters through
    both sub-losses (one module, two functional handles), which plain DDP
    counts as "ready twice"; a static graph is traced once and reduces each
    parameter once.
    """
    if not info.enabled:
        return module
    return DistributedDataParallel(module, static_graph=True)


def make_distributed_optimizer(params: Iterable[torch.nn.Parameter], info: DistInfo, *, zero: bool, lr: float,
                               betas: tuple[float, float], weight_decay: float) -> torch.optim.Optimizer:
    """AdamW, sharded over processes with ``ZeroRedundancyOptimizer`` when ``zero`` and distributed."""
    params = [p for p in params if p.requires_grad]
    if zero and info.enabled:
        return ZeroRedundancyOptimizer(params, optimizer_class=torch.optim.AdamW, lr=lr, betas=betas,
                                       weight_decay=weight_decay, fused=True)
    return make_optimizer(params, lr=lr, betas=betas, weight_decay=weight_decay)


def optimizer_state(optimizer: torch.optim.Optimizer, info: DistInfo) -> dict | None:
    """The full optimiser state on rank 0 (ZeRO shards are gathered first); ``None`` elsewhere."""
    if isinstance(optimizer, ZeroRedundancyOptimizer):
        optimizer.consolidate_state_dict(to=0)
    return optimizer.state_dict() if info.is_main else None
