"""Fully sharded data parallelism (FSDP2, ``torch.distributed.fsdp.fully_shard``) for models too large to
replicate on every process (``TrainConfig.fsdp``, under ``torchrun``).

Each process keeps a ``1 / world_size`` shard of every parameter, gradient and AdamW moment (DTensors over
the default device mesh). A unit's weights are all-gathered for its forward, freed after it, gathered again
for its backward, and its gradients reduce-scattered (averaged over the processes) behind it, so at any time
only the unit at work is whole. The units (:func:`shard_fsdp`):

* each depth of the mixture of transformers (:class:`~aed_rl.modules.experts.JointLayer`), most of a
  world action model's weights;
* each network a loss calls on its own, apart from the model's forward (the MT loss's transition predictor):
  FSDP gathers a unit in the unit's own forward hooks, so a network called from outside the root's forward
  must be a unit of its own;
* the model itself, the root unit holding the rest (embeddings, heads, the prefix);
* an EMA of the weights, sharded as the weights are.

Checkpoints stay the single-process format: the model's and the optimiser's full state, gathered to rank 0
(:func:`full_model_state`, :func:`full_optimizer_state`), so a checkpoint trained under FSDP resumes under
DDP or on one process and the other way round (:func:`load_optimizer_shards`).
"""
from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn
from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict
from torch.distributed.fsdp import fully_shard
from torch.distributed.tensor import DTensor, distribute_tensor
from torch.optim.swa_utils import AveragedModel

from aed_rl.modules.experts import JointLayer

__all__ = ["shard_fsdp", "networks_called_apart", "full_tensor", "full_model_state", "full_optimizer_state",
           "load_optimizer_shards"]


def networks_called_apart(loss: nn.Module, model: nn.Module) -> list[nn.Module]:
    """The submodules of ``model`` that ``loss``'s sub-losses hold as networks of their own (TorchRL keeps a
    loss's networks out of its ``_modules``) and so call outside ``model``'s forward."""
    inside = {id(m) for m in model.modules()} - {id(model)}
    return [network for sub in loss.modules() for network in vars(sub).values()
            if isinstance(network, nn.Module) and id(network) in inside]


def shard_fsdp(model: nn.Module, networks: Iterable[nn.Module] = (), average: AveragedModel | None = None) -> None:
    """Shard ``model`` in place over every process: each :class:`~aed_rl.modules.experts.JointLayer` and each
    of ``networks`` (:func:`networks_called_apart`) a unit, ``model`` the root unit. Build the loss and the
    optimiser on ``model`` afterwards: they must hold the sharded parameters.

    ``average``, an EMA of ``model`` (never run, only updated and saved), is sharded as one unit: FSDP cuts
    every parameter along its first dimension whatever its unit, so each process averages its own shards.
    """
    for module in [m for m in model.modules() if isinstance(m, JointLayer)] + list(networks):
        fully_shard(module)
    fully_shard(model)
    if average is not None:
        fully_shard(average.module)


def full_tensor(value: torch.Tensor) -> torch.Tensor:
    """A DTensor's whole tensor (a collective: every process calls it); any other tensor as it is."""
    return value.full_tensor() if isinstance(value, DTensor) else value


def full_model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """``model``'s state_dict (of a sharded model, or of an EMA holding one) with whole tensors on the CPU, on
    rank 0 (empty elsewhere); every process calls it."""
    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def full_optimizer_state(optimizer: torch.optim.Optimizer) -> dict:
    """``optimizer.state_dict()`` with each sharded moment gathered whole (every process calls it), as a
    single-process AdamW's state over the same parameters."""
    state = optimizer.state_dict()
    return {**state, "state": {i: {k: full_tensor(v).cpu() if torch.is_tensor(v) else v for k, v in entry.items()}
                               for i, entry in state["state"].items()}}


def load_optimizer_shards(optimizer: torch.optim.Optimizer, state: dict, params: list[torch.Tensor]) -> None:
    """Load a whole ``state`` (:func:`full_optimizer_state`'s, or a single-process one) into ``optimizer`` over
    the sharded ``params``: each moment shaped like its parameter cut to this process's shard."""
    ids = [i for group in state["param_groups"] for i in group["params"]]
    sharded = {}
    for i, param in zip(ids, params):
        sharded[i] = {k: distribute_tensor(v.to(param.device), param.device_mesh, param.placements)
                      if isinstance(param, DTensor) and torch.is_tensor(v) and v.shape == param.shape else v
                      for k, v in state["state"].get(i, {}).items()}
    optimizer.load_state_dict({**state, "state": {i: entry for i, entry in sharded.items() if entry}})
