"""Atomic, pickle-free training checkpoints.

A checkpoint is one ``torch.save`` file that holds only tensors and plain
Python containers/scalars/strings, so it loads with
``torch.load(weights_only=True)``: opening a checkpoint someone sent you runs
no code. It carries everything needed to resume a run exactly (model,
optimiser, scheduler, step, every RNG state) or to deploy a policy (model,
config, tokenizer state, normalisation statistics).

Writes go to a temporary file in the same directory, are flushed to disk, then
renamed over the target: a run killed mid-save leaves the previous checkpoint
intact and never a half-written one.
"""
from __future__ import annotations

import os
import pickle
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aed_rl.files import disk_full_as_error

__all__ = ["save_checkpoint", "load_checkpoint", "get_rng_state", "set_rng_state", "CheckpointError"]

FORMAT = "aed_rl.checkpoint"
FORMAT_VERSION = 1
REQUIRED = ("format", "format_version", "step", "model")


class CheckpointError(ValueError):
    """A file that is not a valid aed_rl checkpoint."""


def get_rng_state() -> dict[str, Any]:
    """Python, NumPy, torch (and, once CUDA is in use, every GPU's) RNG states as weights-only-loadable values."""
    _, keys, pos, has_gauss, cached = np.random.get_state()
    version, py_state, gauss = random.getstate()
    return {
        "python": {"version": version, "state": list(py_state), "gauss": gauss},
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
        "torch": torch.get_rng_state(),
        **({"cuda": torch.cuda.get_rng_state_all()} if torch.cuda.is_initialized() else {}),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`get_rng_state` returned (the GPUs' states where this process sees as many GPUs)."""
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss"]))
    np_state = state["numpy"]
    np.random.set_state(("MT19937", np_state["keys"].numpy().astype(np.uint32), np_state["pos"],
                         np_state["has_gauss"], np_state["cached"]))
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


def save_checkpoint(path: str | os.PathLike, *, step: int, model: dict, **extra: Any) -> Path:
    """Write a checkpoint atomically.

    Args:
        path: target file.
        step: optimiser steps taken so far.
        model: the model's ``state_dict()``.
        **extra: anything else weights-only-serialisable: ``optimizer``,
            ``scheduler`` (their ``state_dict()``), ``rng`` (:func:`get_rng_state`),
            ``config`` (a dict), ``tokenizer`` (``FASTActionTokenizer.state_dict()``),
            ``normalization`` (dict of tensors), ...

    Raises:
        DiskFull: the disk (or the file-size limit) is full; ``path`` keeps its previous content
            and no temporary file is left.

    Examples:
        >>> import tempfile, torch
        >>> net = torch.nn.Linear(2, 2)
        >>> path = save_checkpoint(tempfile.mkdtemp() + "/ckpt.pt", step=3, model=net.state_dict())
        >>> load_checkpoint(path)["step"]
        3
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "step": int(step), "model": model, **extra}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with disk_full_as_error(path), os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and validate a checkpoint with ``torch.load(weights_only=True)``.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: truncated or corrupted, written by something else,
            or of an unsupported format version; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:  # torch's own message would advise weights_only=False: never
        raise CheckpointError(f"{path} is not a loadable aed_rl checkpoint: not a torch file of plain tensors "
                              "(corrupted, or holding pickled objects, which are never loaded)") from err
    except Exception as err:  # truncated zip, not a torch file at all
        raise CheckpointError(f"{path} is not a loadable aed_rl checkpoint: {type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''}") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an aed_rl checkpoint (no {FORMAT!r} format marker)")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format_version {payload.get('format_version')!r} is not supported "
                              f"(this aed_rl reads {FORMAT_VERSION})")
    missing = [key for key in REQUIRED if key not in payload]
    if missing:
        raise CheckpointError(f"{path} lacks {missing}")
    return payload
