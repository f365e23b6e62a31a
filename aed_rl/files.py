"""Safe writes to the directories a run owns: one writer at a time, and a full disk said plainly.

* :func:`exclusive_directory` takes an advisory lock (``flock``) on ``<dir>/.lock``
  for the length of a run, so a second ``train`` or ``collect`` into the same
  directory is refused instead of silently overwriting the first. The lock dies
  with its process: a killed run leaves no stale lock.
* :func:`require_free_space` refuses a write that cannot fit before it starts.
* :func:`write_text_atomic` (and :func:`write_bytes_atomic`) writes a file through a temporary one renamed into
  place, so a killed run never leaves half a file.
* :func:`disk_full_as_error` turns the errors a full disk raises deep inside
  NumPy, tensordict or ``torch.save`` (``ENOSPC``, ``EFBIG``, torch's
  ``PytorchStreamWriter failed writing``) into one :class:`DiskFull` naming the path.
"""
from __future__ import annotations

import errno
import fcntl
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["DirectoryBusy", "DiskFull", "LOCK_NAME", "exclusive_directory", "require_free_space",
           "disk_full_as_error", "disk_full_cause", "write_text_atomic", "write_bytes_atomic"]

LOCK_NAME = ".lock"
_FULL_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT}
_FULL_MESSAGES = ("PytorchStreamWriter failed writing", "File too large", "No space left on device", "Disk quota exceeded")
#: ``mkdir`` errors that are the caller's path, not the machine: refused as ``ValueError``.
_CANNOT_CREATE = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.EEXIST}


class DirectoryBusy(ValueError):
    """Another process holds the directory's lock."""


class DiskFull(OSError):
    """A write failed for want of space (or of the file-size limit); the message names the path."""


@contextmanager
def exclusive_directory(path: str | os.PathLike, what: str, *, wait: bool = False) -> Iterator[Path]:
    """Hold an exclusive lock on directory ``path`` (created if absent) while the block runs.

    Args:
        path: the directory a run writes into.
        what: what writes there, for the message (``"aed-rl train"``).
        wait: wait for another holder to let go instead of raising (for a short write, e.g. a report's files).

    Raises:
        DirectoryBusy: another process holds the lock; the message names it and its pid.
        ValueError: ``path`` is a file, or cannot be created (no permission, a read-only file system).

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> with exclusive_directory(root, "demo"):
        ...     try:
        ...         with exclusive_directory(root, "demo"):
        ...             pass
        ...     except DirectoryBusy as err:
        ...         print("refused")
        refused
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} is a file; {what} expected a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        if err.errno not in _CANNOT_CREATE:
            raise
        raise ValueError(f"{what} cannot create the directory {path}: {err.strerror}") from err
    lock_file = path / LOCK_NAME
    fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            raise DirectoryBusy(f"{path} is in use by another {what} (pid {holder}); wait for it to finish "
                                f"or choose another directory") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the lock


def require_free_space(path: str | os.PathLike, nbytes: int, what: str) -> None:
    """Raise :class:`DiskFull` when the file system of ``path`` (or its nearest existing parent) has
    fewer than ``nbytes`` free.

    Examples:
        >>> require_free_space(".", 1, "a test")
        >>> try:
        ...     require_free_space(".", 10**30, "a test")
        ... except DiskFull as err:
        ...     print(str(err).split(",")[0])
        disk full: a test needs 1e+21 GB in .
    """
    probe = Path(path).absolute()
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < nbytes:
        raise DiskFull(f"disk full: {what} needs {nbytes / 1e9:.3g} GB in {path}, {free / 1e9:.3g} GB are free")


def disk_full_cause(err: BaseException | None) -> BaseException | None:
    """The error in ``err``'s chain that says the disk is full, or ``None``."""
    # torch.save reports a failed write as a RuntimeError from its zip writer, without the errno, or (into a
    # file object) as an ``inline_container.cc`` one raised while handling the write's OSError; a memmap that
    # cannot grow as "unable to resize file ... File too large": follow the chain, read the message
    while err is not None:
        if isinstance(err, OSError) and err.errno in _FULL_ERRNOS:
            return err
        if isinstance(err, RuntimeError) and any(text in str(err) for text in _FULL_MESSAGES):
            return err
        err = err.__cause__ or err.__context__
    return None


@contextmanager
def disk_full_as_error(path: str | os.PathLike) -> Iterator[None]:
    """Re-raise a full-disk failure of the block as :class:`DiskFull` naming ``path``; other errors pass."""
    try:
        yield
    except DiskFull:
        raise
    except (OSError, RuntimeError) as err:
        full = disk_full_cause(err)
        if full is None:
            raise
        raise DiskFull(f"disk full (or file-size limit) while writing {path}: "
                       f"{str(full).splitlines()[0] if str(full) else type(full).__name__}") from err


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` through a temporary file in the same directory, then rename it into place.

    Examples:
        >>> import tempfile
        >>> write_text_atomic(tempfile.mkdtemp() + "/a/b.txt", "hi").read_text()
        'hi'
    """
    return write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` as :func:`write_text_atomic` writes text: a reader never sees half of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
