"""Optimiser state by parameter name: a resumed run's moments go to the parameters they belong to.

``torch.optim`` saves its per-parameter state by position in the parameter list, so a checkpoint
resumes correctly only while the network lists its parameters in the same order. A checkpoint keeps
the names in that order (``parameter_names``); :func:`optimizer_state_in_order` moves a saved state
to the order of the network it resumes into. Checkpoints from before the names were kept list them
implicitly: their ``model`` state_dict holds the parameters in the order they were trained in, under
the names they had then. Former names, kept or implicit, are renamed as the network's ``load_state_dict``
renames them (:data:`~aed_rl.modules.world_action_model.LEGACY_PARAMETER_NAMES`,
:func:`~aed_rl.modules.experts.current_layer_name`).

Examples:
    >>> state = {"state": {0: "moments of a", 1: "moments of b"}, "param_groups": [{"lr": 1.0, "params": [0, 1]}]}
    >>> optimizer_state_in_order(state, ["a", "b"], ["b", "a"])["state"]
    {0: 'moments of b', 1: 'moments of a'}
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import torch
from torch import nn

from aed_rl.modules.experts import current_layer_name
from aed_rl.modules.world_action_model import LEGACY_PARAMETER_NAMES

__all__ = ["parameter_names", "saved_parameter_names", "optimizer_state_in_order", "check_state_shapes"]


def parameter_names(network: nn.Module, params: Iterable[torch.Tensor]) -> list[str] | None:
    """The names in ``network`` of the optimiser's ``params``, in order; ``None`` if one is not the network's."""
    names = {id(p): name for name, p in network.named_parameters()}
    params = list(params)
    return [names[id(p)] for p in params] if all(id(p) in names for p in params) else None


def saved_parameter_names(checkpoint: Mapping, current: Sequence[str]) -> list[str] | None:
    """The names of the optimiser's parameters when ``checkpoint`` was written: its ``parameter_names``, or
    (a checkpoint from before they were kept) its ``model`` state_dict's parameter entries, in their order,
    renamed to today's names; ``None`` when neither gives the same set of names as ``current``."""
    known = set(current)
    names = checkpoint.get("parameter_names")
    if names is None:
        names = [name for name in (_renamed(key, known) for key in checkpoint.get("model", {})) if name in known]
    else:
        names = [_renamed(name, known) for name in names]
    return names if sorted(names) == sorted(current) else None


def _renamed(key: str, known: set[str]) -> str:
    key = current_layer_name(key)
    for before, now in LEGACY_PARAMETER_NAMES:
        if key.startswith(before) and key not in known and (renamed := now + key[len(before):]) in known:
            return renamed
    return key


def optimizer_state_in_order(state: dict, saved: Sequence[str], current: Sequence[str]) -> dict:
    """``state`` (an ``Optimizer.state_dict()`` of one parameter group, over parameters named ``saved``)
    with each parameter's entry moved to its position in ``current``; unchanged when the orders agree or
    there are several groups (the optimiser's own checks then apply)."""
    if list(saved) == list(current) or len(state["param_groups"]) != 1:
        return state
    position = {name: i for i, name in enumerate(saved)}
    (group,) = state["param_groups"]
    ids = group["params"]  # the saved ids, by saved position
    moved = {new: state["state"][ids[position[name]]] for new, name in enumerate(current)
             if ids[position[name]] in state["state"]}
    return {"state": moved, "param_groups": [{**group, "params": list(range(len(current)))}]}


def check_state_shapes(state: dict, params: Sequence[torch.Tensor]) -> None:
    """Refuse an optimiser ``state`` whose moments do not have the shapes of ``params`` (position by position):
    ``torch.optim`` does not check, and a fused step over mismatched moments crashes the process."""
    ids = [i for group in state["param_groups"] for i in group["params"]]
    if len(ids) != len(params):
        raise ValueError(f"its optimiser holds {len(ids)} parameters, this run's {len(params)}")
    for position, (i, param) in enumerate(zip(ids, params)):
        for name, value in state["state"].get(i, {}).items():
            if torch.is_tensor(value) and value.ndim and value.shape != param.shape:
                raise ValueError(f"optimiser state {name!r} of parameter {position} is "
                                 f"{list(value.shape)}, the parameter {list(param.shape)}")
