"""Where models and batches live: ``device`` settings (``auto``, ``cpu``, ``cuda``, ``cuda:N``) resolved and checked.

Every command that runs a model takes ``device`` (``TrainConfig.device``, ``--device``): ``auto``
picks the first CUDA GPU when torch sees one, else the CPU. A device that is not there is refused
before any work starts, naming it and what torch sees. Envs, datasets and stage caches stay on the
CPU, and a checkpoint written on any device loads on any other (``load_checkpoint`` maps every tensor
to the CPU; the model then moves where it runs).

Examples:
    >>> resolve_device("cpu")
    device(type='cpu')
    >>> resolve_device("tpu")
    Traceback (most recent call last):
        ...
    ValueError: device='tpu': expected 'auto', 'cpu', 'cuda' or 'cuda:N'
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["CPU", "DEVICES", "check_device_name", "resolve_device", "to_device"]

#: The accepted spellings (``cuda:N`` for GPU ``N``).
DEVICES = ("auto", "cpu", "cuda")
CPU = torch.device("cpu")


def check_device_name(name: str) -> None:
    """``ValueError`` naming ``name`` unless it is one of :data:`DEVICES` or ``cuda:N`` (spelling only)."""
    kind, _, index = str(name).partition(":")
    if kind not in DEVICES or (index and (kind != "cuda" or not index.isdigit())):
        raise ValueError(f"device={name!r}: expected 'auto', 'cpu', 'cuda' or 'cuda:N'")


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """The ``torch.device`` that ``name`` means; ``ValueError`` naming it when it is unknown or absent."""
    name = str(name)
    check_device_name(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    kind, _, index = name.partition(":")
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device={name!r}: torch sees no CUDA GPU (torch {torch.__version__}, "
                             f"CUDA build {torch.version.cuda}); use device=cpu or device=auto")
        if index and int(index) >= torch.cuda.device_count():
            raise ValueError(f"device={name!r}: torch sees {torch.cuda.device_count()} CUDA GPU(s) "
                             f"(cuda:0 .. cuda:{torch.cuda.device_count() - 1})")
    return torch.device(name)


def to_device(batch: TensorDictBase, device: torch.device) -> TensorDictBase:
    """``batch`` on ``device``: unchanged when already there (a device-less one, as replay buffers give, counts as
    the CPU's); to a GPU through pinned memory, without blocking."""
    if batch.device == device or (batch.device is None and device.type == "cpu"):
        return batch
    if device.type == "cuda":
        return batch.pin_memory().to(device, non_blocking=True)
    return batch.to(device)

