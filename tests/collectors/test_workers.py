"""worker_pool: a dead worker is an error, and a failed block stops the running workers."""
import os
import time

import pytest

from aed_rl.collectors.workers import WorkerDied, worker_pool


def _nothing() -> None:
    pass


def _sleep_then_pid(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def _die() -> None:
    os._exit(3)


@pytest.mark.timeout(120)
def test_a_dead_worker_is_worker_died():
    with pytest.raises(WorkerDied, match="collect: a worker process died"):
        with worker_pool(1, "collect", _nothing) as pool:
            pool.submit(_die).result()


@pytest.mark.timeout(120)
def test_a_failed_block_terminates_the_workers_running_jobs():
    with pytest.raises(KeyboardInterrupt):
        with worker_pool(2, "evaluate", _nothing) as pool:
            assert pool.submit(_sleep_then_pid, 0).result() > 0  # the workers are up
            pool.submit(_sleep_then_pid, 600)
            processes = list(pool._processes.values())
            raise KeyboardInterrupt  # the user stops the run while a job is running
    for process in processes:
        process.join(10)
    assert all(not process.is_alive() for process in processes)


@pytest.mark.timeout(120)
def test_a_bad_file_descriptor_after_a_death_is_worker_died_and_before_it_stays_itself():
    # Python 3.11's executor can fail a submit with EBADF once a dead worker has broken it
    with pytest.raises(WorkerDied, match="evaluate: a worker process died"):
        with worker_pool(1, "evaluate", _nothing) as pool:
            future = pool.submit(_die)
            with pytest.raises(Exception):
                future.result()
            assert pool._broken
            raise OSError(9, "Bad file descriptor")
    with pytest.raises(OSError, match="Bad file descriptor"):  # a file error of the block itself
        with worker_pool(1, "evaluate", _nothing) as pool:
            raise OSError(9, "Bad file descriptor")
