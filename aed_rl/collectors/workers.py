"""Worker processes that fail loudly: a worker that dies raises :class:`WorkerDied` instead of hanging.

``multiprocessing.Pool`` replaces a worker killed outside Python (a MuJoCo
abort, ``os._exit``, the OOM killer's SIGKILL) and waits forever for the job it
took along; ``concurrent.futures.ProcessPoolExecutor`` marks itself broken and
fails every pending job at once. Collection and evaluation both run their
workers through :func:`worker_pool`. Its workers also end when the process that
started them dies (:func:`exit_with_parent`): a killed run leaves no worker
computing on.
"""
from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager

import torch

__all__ = ["WorkerDied", "exit_with_parent", "worker_pool"]


def exit_with_parent(poll_seconds: float = 1.0) -> None:
    """End this process (exit code 1) within ``poll_seconds`` of its parent's death, whatever killed the
    parent (a SIGKILL or SIGTERM runs none of its clean-up). A daemon thread watches for this process being
    handed to another parent."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_seconds)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _start_worker(initializer: Callable[..., None], *initargs) -> None:
    exit_with_parent()
    initializer(*initargs)


class WorkerDied(RuntimeError):
    """A worker process ended without returning its job's result."""


@contextmanager
def worker_pool(workers: int, what: str, initializer: Callable[..., None],
                initargs: tuple = ()) -> Iterator[ProcessPoolExecutor]:
    """A ``spawn`` :class:`~concurrent.futures.ProcessPoolExecutor` of ``workers`` processes for the block.

    Each worker runs ``initializer(*initargs)`` first, and ends when this process dies. Pending jobs are
    cancelled when the block ends.

    Args:
        workers: processes.
        what: who runs them, for the message (``"evaluate"``).

    Raises:
        WorkerDied: a worker died during the block (its jobs' results are lost); the message names ``what``.
    """
    pool = ProcessPoolExecutor(workers, mp_context=torch.multiprocessing.get_context("spawn"),
                               initializer=_start_worker, initargs=(initializer, *initargs))
    try:
        yield pool
    except (BrokenProcessPool, OSError) as err:
        # Python 3.11's executor may also fail a submit with EBADF once a dead worker has broken it (its wake-up
        # pipe closed under the submitting thread): the same death, not a file error of the block
        if isinstance(err, OSError) and not pool._broken:
            _terminate(pool)
            raise
        raise WorkerDied(f"{what}: a worker process died (a crash outside Python such as a MuJoCo abort or a "
                         "kill, or a script that starts workers without `if __name__ == '__main__':`); "
                         "rerun with one worker to see the error") from err
    except BaseException:
        _terminate(pool)
        raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _terminate(pool: ProcessPoolExecutor) -> None:
    """The block failed (an error, Ctrl-C): stop the workers' running jobs too, or the interpreter's exit would
    wait for them (Python 3.11 has no public ``terminate_workers``)."""
    for process in list((pool._processes or {}).values()):
        process.terminate()
