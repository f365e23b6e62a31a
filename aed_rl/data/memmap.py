"""Checked, read-only opening of tensordict memmap directories (dataset steps, stage caches).

A memmap directory (``TensorDict.memmap``, TorchRL's ``LazyMemmapStorage``) is a
``meta.json`` per (nested) TensorDict plus one raw ``<key>.memmap`` file per
tensor. tensordict 0.14.3's ``TensorDict.load_memmap`` maps every writable file
write-through (``MemoryMappedTensor.from_filename`` calls ``torch.from_file(...,
shared=True)``; only a file without write permission is mapped privately), and
``torch.from_file`` with ``shared=True`` grows a file shorter than its recorded
shape with zeros, on disk. :func:`open_memmap` therefore

1. checks every file's size against the shape and dtype its ``meta.json`` records,
2. maps each file copy-on-write (``torch.from_file(..., shared=False)``: opened
   ``O_RDONLY``, lazily paged in; a stray in-place write stays in memory), and
3. checks that every floating-point tensor holds finite numbers only,

raising one ``ValueError`` naming the file (and the first bad row) otherwise.
:func:`content_hashes` gives the SHA-256 of each file's leading rows, remembered
in a small JSON sidecar keyed by the file's ``(size, mtime_ns, inode)``.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

__all__ = ["MemmapLeaf", "check_memmap", "content_hashes", "first_nonfinite_row", "open_memmap"]

META_NAME = "meta.json"
_PLAIN_KEY = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")  # names tensordict stores unencoded; no path tricks
#: A file modified this recently is hashed but not remembered: a write within the same mtime tick
#: (coarse on some file systems) could otherwise leave its old hash standing (git's "racy" entries).
_SETTLED_NS = 2_000_000_000


@dataclass(frozen=True)
class MemmapLeaf:
    """One tensor of a memmap directory: its nested ``key``, raw ``file``, ``dtype`` and ``shape``."""

    key: tuple[str, ...]
    file: Path
    dtype: torch.dtype
    shape: tuple[int, ...]

    @property
    def row_bytes(self) -> int:
        """Bytes of one row (one index of the leading dimension)."""
        return math.prod(self.shape[1:]) * self.dtype.itemsize


def check_memmap(directory: str | os.PathLike) -> tuple[list[int], list[MemmapLeaf]]:
    """The batch size and the tensors of memmap ``directory``, every file's size checked.

    Returns:
        ``(batch_size, leaves)``: the root TensorDict's batch size and its tensors, nested ones included.

    Raises:
        ValueError: naming the ``meta.json`` that is missing, unreadable or holds something other than
            plain tensors, or the ``.memmap`` file that is missing or whose size is not
            ``prod(shape) * itemsize`` (truncated, or overwritten by something else).
    """
    directory = Path(directory)
    batch_size, leaves = _read_meta(directory, ())
    for leaf in leaves:
        expected = math.prod(leaf.shape) * leaf.dtype.itemsize
        if expected == 0:
            continue  # tensordict writes no file for an empty tensor
        try:
            size = leaf.file.stat().st_size
        except FileNotFoundError:
            raise ValueError(f"{leaf.file}: missing; {directory} is incomplete") from None
        if size != expected:
            raise ValueError(f"{leaf.file}: {size} bytes, expected {expected} for {leaf.dtype} "
                             f"{list(leaf.shape)} (a truncated or overwritten file); it was left as it is")
    return batch_size, leaves


def _read_meta(directory: Path, prefix: tuple[str, ...]) -> tuple[list[int], list[MemmapLeaf]]:
    meta_file = directory / META_NAME
    try:
        meta = json.loads(meta_file.read_text())
    except FileNotFoundError:
        raise ValueError(f"{meta_file}: missing; {directory} is not a complete tensordict memmap") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{meta_file}: unreadable ({err})") from err

    def fail(message: str) -> None:
        raise ValueError(f"{meta_file}: {message}")

    if not isinstance(meta, dict) or meta.get("_type") != str(TensorDict):
        fail(f"not a TensorDict memmap (_type {meta.get('_type') if isinstance(meta, dict) else None!r})")
    batch_size = meta.get("shape")
    if not _is_shape(batch_size):
        fail(f"'shape' is {batch_size!r}, expected a list of non-negative ints")
    leaves = []
    for key, entry in meta.items():
        if key in ("shape", "device", "_type"):
            continue
        if not isinstance(entry, dict) or not _PLAIN_KEY.fullmatch(key):
            fail(f"entry {key!r} is not a tensor or TensorDict entry with a plain name")
        if "type" in entry:
            if entry["type"] != "TensorDict":
                fail(f"entry {key!r} is a {entry['type']!r}; only tensors and TensorDicts are read")
            leaves += _read_meta(directory / key, (*prefix, key))[1]
            continue
        dtype = getattr(torch, str(entry.get("dtype", "")).removeprefix("torch."), None)
        shape = entry.get("shape")
        if not isinstance(dtype, torch.dtype) or not _is_shape(shape) or entry.get("is_nested", False):
            fail(f"entry {key!r} has dtype {entry.get('dtype')!r} and shape {shape!r}, expected a torch dtype "
                 "and a list of non-negative ints (nested tensors are not read)")
        if shape[:len(batch_size)] != batch_size:
            fail(f"entry {key!r} has shape {shape}, which does not start with the batch size {batch_size}")
        leaves.append(MemmapLeaf((*prefix, key), directory / f"{key}.memmap", dtype, tuple(shape)))
    return batch_size, leaves


def _is_shape(value: object) -> bool:
    return isinstance(value, list) and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in value)


def open_memmap(directory: str | os.PathLike, rows: int | None = None) -> TensorDict:
    """Opens memmap ``directory`` read-only, after :func:`check_memmap`, as a TensorDict of plain tensors.

    Args:
        directory: a directory written by ``TensorDict.memmap`` or TorchRL's ``LazyMemmapStorage``.
        rows: keep the first ``rows`` rows only (a storage's capacity may exceed the rows in use);
            ``None`` keeps all. Only the kept rows are checked for finite values.

    Returns:
        TensorDict ``[rows, ...]``: each tensor maps its file copy-on-write (nothing is ever written back;
        the frames, uint8, are paged in only when read, while the float tensors are read once for the
        finite-value check).

    Raises:
        ValueError: as :func:`check_memmap`; when the directory holds fewer than ``rows`` rows; or naming
            the file and first row of a floating-point tensor that holds NaN or infinity.
    """
    batch_size, leaves = check_memmap(directory)
    if rows is not None and (not batch_size or batch_size[0] < rows):
        raise ValueError(f"{Path(directory) / META_NAME}: holds a batch of {batch_size}, expected at least {rows} rows")
    tensors = {}
    for leaf in leaves:
        numel = math.prod(leaf.shape)
        tensor = (torch.from_file(str(leaf.file), shared=False, size=numel, dtype=leaf.dtype) if numel
                  else torch.empty(numel, dtype=leaf.dtype)).view(leaf.shape)
        tensors[leaf.key] = tensor if rows is None else tensor[:rows]
        if tensor.is_floating_point() and (row := first_nonfinite_row(tensors[leaf.key])) is not None:
            raise ValueError(f"{leaf.file}: row {row} holds NaN or infinity, expected finite numbers (a corrupt file?)")
    kept = batch_size if rows is None else [rows, *batch_size[1:]]
    return TensorDict(tensors, batch_size=kept)


def first_nonfinite_row(tensor: torch.Tensor) -> int | None:
    """The first index ``i`` of the leading dimension where ``tensor[i]`` holds NaN or infinity, else ``None``.

    Examples:
        >>> first_nonfinite_row(torch.tensor([[0.0, 1.0], [2.0, float("nan")], [float("inf"), 0.0]]))
        1
    """
    if tensor.numel() == 0:
        return None
    low, high = torch.aminmax(tensor)  # NaN propagates: finite extremes mean finite values (40x isfinite's speed)
    if torch.isfinite(low) and torch.isfinite(high):
        return None
    return int((~torch.isfinite(tensor).reshape(len(tensor), -1).all(1)).nonzero()[0]) if tensor.dim() else 0


def content_hashes(directory: str | os.PathLike, rows: int, memo: str | os.PathLike | None = None
                   ) -> dict[str, str]:
    """SHA-256 of the first ``rows`` rows of each file of memmap ``directory`` (checked by :func:`check_memmap`).

    Only the leading rows are hashed: a storage's unused capacity (sparse zeros) costs nothing.

    Args:
        directory: a memmap directory.
        rows: rows of each tensor to hash (the rows in use).
        memo: a JSON sidecar remembering each hash by the file's resolved path, ``(size, mtime_ns,
            inode)`` and the bytes hashed, so an unchanged file is not read again; ``None``: always hash.
            Files modified in the last two seconds are not remembered. A sidecar that cannot be read or
            written is ignored (it only saves time).

    Returns:
        file path relative to ``directory`` (``"observation/state.memmap"``) -> hex digest.
    """
    directory = Path(directory)
    memo_file = None if memo is None else Path(memo)
    remembered = _read_memo(memo_file)
    hashes, changed = {}, False
    for leaf in check_memmap(directory)[1]:
        nbytes = min(rows, leaf.shape[0]) * leaf.row_bytes if leaf.shape else leaf.row_bytes
        name = leaf.file.relative_to(directory).as_posix()
        if not nbytes:
            hashes[name] = hashlib.sha256().hexdigest()
            continue
        stat, where = leaf.file.stat(), str(leaf.file.resolve())
        ident = [stat.st_size, stat.st_mtime_ns, stat.st_ino, nbytes]
        entry = remembered.get(where)
        if isinstance(entry, dict) and entry.get("stat") == ident and isinstance(entry.get("sha256"), str):
            hashes[name] = entry["sha256"]
            continue
        hashes[name] = _sha256_prefix(leaf.file, nbytes)
        if time.time_ns() - stat.st_mtime_ns > _SETTLED_NS:
            remembered[where], changed = {"stat": ident, "sha256": hashes[name]}, True
    if memo_file is not None and changed:
        tmp = memo_file.with_name(f".{memo_file.name}.{os.getpid()}.tmp")
        try:
            memo_file.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(remembered, indent=1))
            os.replace(tmp, memo_file)
        except OSError:
            tmp.unlink(missing_ok=True)
    return hashes


def _read_memo(memo_file: Path | None) -> dict:
    try:
        memo = json.loads(memo_file.read_text()) if memo_file is not None else {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return memo if isinstance(memo, dict) else {}


def _sha256_prefix(file: Path, nbytes: int) -> str:
    """SHA-256 of the first ``nbytes`` bytes of ``file``."""
    digest = hashlib.sha256()
    with open(file, "rb") as f:
        buffer = memoryview(bytearray(1 << 20))
        left = nbytes
        while left:
            n = f.readinto(buffer[:min(left, len(buffer))])
            if not n:
                raise ValueError(f"{file}: ended {left} bytes before the {nbytes} to hash (truncated meanwhile?)")
            digest.update(buffer[:n])
            left -= n
    return digest.hexdigest()
