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


_PARENT = """
import sys, time
from aed_rl.collectors.workers import worker_pool

def main():
    with worker_pool(1, "evaluate", int) as pool:  # int(): an initializer that does nothing
        print(pool.submit(__import__("os").getpid).result(), flush=True)  # the worker's pid
        pool.submit(time.sleep, 600)
        time.sleep(600)

if __name__ == "__main__":
    main()
"""


@pytest.mark.timeout(120)
def test_the_workers_end_when_the_process_that_started_them_is_killed(tmp_path):
    import signal
    import subprocess
    import sys

    script = tmp_path / "parent.py"
    script.write_text(_PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": os.getcwd()})
    worker = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)  # no clean-up runs in the parent
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return  # the worker is gone, mid-job
        with open(f"/proc/{worker}/stat") as stat:
            if stat.read().split()[2] == "Z":  # ended, not yet reaped by its new parent
                return
        time.sleep(0.2)
    os.kill(worker, signal.SIGKILL)
    pytest.fail(f"worker {worker} still runs 30 s after its parent was killed")
