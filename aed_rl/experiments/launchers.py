"""Where an experiment's runs execute when not one after another in the calling process: worker processes
on this machine (:class:`LocalLauncher`) or SLURM jobs submitted through ``submitit`` (:class:`SubmititLauncher`).

A launcher runs *tasks* (:class:`Task`): picklable callables ``task(threads)`` that run with ``threads``
torch threads and return the error of each of their ``task.size`` runs (``None``: the run completed).
:meth:`launch` returns every task's errors once all tasks have ended, in the tasks' order. A task whose
process dies or whose job is killed fails its own runs only: the other tasks go on.
"""
from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Sequence
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Protocol

from aed_rl.collectors.workers import exit_with_parent
from aed_rl.experiments.spec import ExperimentError

__all__ = ["Task", "LocalLauncher", "SubmititLauncher", "SUBMITIT_CLUSTERS", "visible_gpus"]

log = logging.getLogger(__name__)

#: submitit's executors that :class:`SubmititLauncher` takes: SLURM, or this machine (to try a set-up).
SUBMITIT_CLUSTERS = ("slurm", "local")


class Task(Protocol):
    """What a launcher runs: ``task(threads)`` -> the error of each of its ``size`` runs (``None``: completed).

    ``label`` names the task in messages, ``name`` in file names (its log's).
    """

    label: str
    name: str
    size: int

    def __call__(self, threads: int) -> list[str | None]: ...


def _check_int(flag: str, value: int, least: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise ExperimentError(f"{flag} must be an int >= {least}, got {value!r}")


def _report_end(index: int, tasks: Sequence[Task], errors: Sequence[str | None], seconds: float) -> None:
    """One line when task ``index`` (0-based) has ended, ``seconds`` after it started (a job: after its
    array's submission): done, or why its runs failed."""
    failed = dict.fromkeys(error for error in errors if error)  # a dead worker fails its runs with one error
    outcome = f"FAILED: {'; '.join(failed)}" if failed else "done"
    log.info("== [%d/%d] %s: %s (%.0f s)", index + 1, len(tasks), tasks[index].label, outcome, seconds)


def visible_gpus() -> list[str]:
    """The GPUs this process may use, as ``CUDA_VISIBLE_DEVICES`` names them (``[]`` without one)."""
    import torch

    if not torch.cuda.is_available():
        return []
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible:
        return [name.strip() for name in visible.split(",") if name.strip()]
    return [str(i) for i in range(torch.cuda.device_count())]


class LocalLauncher:
    """Up to ``jobs`` tasks at once, each in a ``spawn``\\ ed process of its own with one torch thread.

    A task's output is appended to ``<log_dir>/<task.name>.log``. A process that ends without answering
    (a crash outside Python, a kill) fails its own task's runs, with its exit code. On a machine with GPUs
    each of the ``jobs`` worker slots sees one GPU (``CUDA_VISIBLE_DEVICES``: slot ``i`` the ``i mod n``-th of
    the :func:`visible_gpus`), so runs on ``device=auto`` or ``cuda`` spread over the GPUs instead of all
    taking the first.

    Args:
        jobs: tasks at once; at most the cores this process may use (``os.sched_getaffinity``), so that no
            two one-thread workers share a core.
        log_dir: where the tasks' logs go (created).

    Raises:
        ExperimentError: ``jobs`` not a positive int, or more than the usable cores.
    """

    def __init__(self, jobs: int, log_dir: str | os.PathLike) -> None:
        _check_int("--jobs", jobs, 1)
        cores = len(os.sched_getaffinity(0))
        if jobs > cores:
            raise ExperimentError(f"--jobs {jobs} is more than the {cores} cores this process may use "
                                  f"(one run a core, one torch thread each): give at most --jobs {cores}")
        self.jobs, self.log_dir = jobs, Path(log_dir)

    def launch(self, tasks: Sequence[Task]) -> list[list[str | None]]:
        """Run ``tasks`` in their order, up to ``jobs`` at once; each task's errors (module docstring)."""
        import torch.multiprocessing

        context = torch.multiprocessing.get_context("spawn")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        errors: list[list[str | None] | None] = [None] * len(tasks)
        waiting = list(range(len(tasks)))
        gpus, free_slots = visible_gpus(), list(range(self.jobs))
        running = {}  # a worker's answer pipe -> (its task's index, its process, its log, its start, its slot)
        try:
            while waiting or running:
                while waiting and len(running) < self.jobs:
                    i, slot = waiting.pop(0), free_slots.pop(0)
                    gpu = gpus[slot % len(gpus)] if gpus else None
                    log_path = self.log_dir / f"{tasks[i].name}.log"
                    answer, sender = context.Pipe(duplex=False)
                    process = context.Process(target=_work, args=(tasks[i], log_path, sender, gpu))
                    process.start()
                    sender.close()  # the worker holds the only sending end: the pipe ends with the worker
                    running[answer] = (i, process, log_path, time.perf_counter(), slot)
                    log.info("== [%d/%d] started: %s (log: %s%s)", i + 1, len(tasks), tasks[i].label, log_path,
                             "" if gpu is None else f", GPU {gpu}")
                for answer in wait(list(running)):
                    i, process, log_path, start, slot = running.pop(answer)
                    free_slots.append(slot)
                    try:
                        errors[i] = answer.recv()
                    except EOFError:  # the worker ended without answering
                        errors[i] = None
                    answer.close()
                    process.join()
                    if errors[i] is None:
                        errors[i] = [f"its worker process ended without an answer (exit code "
                                     f"{process.exitcode}); see {log_path}"] * tasks[i].size
                    _report_end(i, tasks, errors[i], time.perf_counter() - start)
        finally:  # an error or Ctrl-C here: the workers still running stop too
            for _, process, _, _, _ in running.values():
                process.terminate()
        return errors


def _work(task: Task, log_path: Path, answer: Connection, gpu: str | None = None) -> None:
    """A worker process of :class:`LocalLauncher`: its output into ``log_path``, one torch thread, only ``gpu``
    visible (when given; before anything initialises CUDA), the task's errors sent back through ``answer``; it
    ends when the launcher dies."""
    exit_with_parent()
    if gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu
    with open(log_path, "a") as stream:
        os.dup2(stream.fileno(), 1)
        os.dup2(stream.fileno(), 2)
    for stream in (sys.stdout, sys.stderr):
        stream.reconfigure(line_buffering=True)  # a crash keeps the log up to its last line
    answer.send(task(1))


class SubmititLauncher:
    """Every task a job of one SLURM job array, submitted through ``submitit`` (the ``cluster`` extra:
    ``pip install 'aed-rl[cluster]'``); each job's task runs with ``cpus_per_task`` torch threads.

    :meth:`launch` waits for every job; an interruption (Ctrl-C) cancels the jobs not yet ended. A job that
    SLURM preempts or that reaches its time limit is requeued through the task's ``checkpoint`` method, when
    it has one (submitit's checkpointing protocol; a time limit at most 3 times).

    Args:
        log_dir: submitit's folder: each job's pickles and ``<job id>_<task>_log.{out,err}``.

    Keyword Args:
        cluster: ``"slurm"``, or ``"local"`` (submitit's local executor: the jobs run on this machine,
            all at once; to try a set-up).
        partition: the SLURM partition (``None``: the cluster's default).
        time_minutes: each job's time limit. Default 12 h.
        cpus_per_task: cores each job asks for, its torch threads. Default 4.
        gpus_per_node: GPUs each job asks for (0: none; with one, training runs on it). Default 0.
        jobs: jobs of the array that run at once (``None``: as many as the cluster gives).
        name: the jobs' name in the queue.

    Raises:
        ExperimentError: submitit is not installed, a setting is out of range, or ``cluster="slurm"`` on a
            machine without SLURM's ``srun``.
    """

    def __init__(self, log_dir: str | os.PathLike, *, cluster: str = "slurm", partition: str | None = None,
                 time_minutes: int = 720, cpus_per_task: int = 4, gpus_per_node: int = 0, jobs: int | None = None,
                 name: str = "aed-rl") -> None:
        try:
            import submitit
        except ImportError:
            raise ExperimentError("--launcher submitit needs the submitit package: pip install 'aed-rl[cluster]' "
                                  "(the cluster extra, submitit==1.5.4)") from None
        if cluster not in SUBMITIT_CLUSTERS:
            raise ExperimentError(f"--submitit-cluster must be one of {list(SUBMITIT_CLUSTERS)}, got {cluster!r}")
        for flag, value, least in (("--slurm-time", time_minutes, 1), ("--slurm-cpus", cpus_per_task, 1),
                                   ("--slurm-gpus", gpus_per_node, 0), ("--jobs", 1 if jobs is None else jobs, 1)):
            _check_int(flag, value, least)
        try:
            self.executor = submitit.AutoExecutor(folder=log_dir, cluster=cluster)
        except RuntimeError as err:  # no srun: not a SLURM machine
            raise ExperimentError(f"--launcher submitit: {err} (--submitit-cluster local runs the jobs on this "
                                  "machine instead)") from None
        # a setting left None is not passed: no `--gpus-per-node=0`, which clusters without GPUs may refuse
        self.executor.update_parameters(name=name, timeout_min=time_minutes, cpus_per_task=cpus_per_task,
                                        gpus_per_node=gpus_per_node or None, slurm_partition=partition,
                                        slurm_array_parallelism=jobs)
        self.cpus_per_task = cpus_per_task
        self._clean_env = submitit.helpers.clean_env

    def launch(self, tasks: Sequence[Task]) -> list[list[str | None]]:
        """Submit ``tasks`` as one job array, wait for every job; each task's errors (module docstring)."""
        start = time.perf_counter()
        # the jobs inherit no SLURM_* variables of an allocation this process may run in
        with self._clean_env(), self.executor.batch():
            jobs = [self.executor.submit(task, self.cpus_per_task) for task in tasks]
        for i, (job, task) in enumerate(zip(jobs, tasks), 1):
            log.info("== [%d/%d] submitted: %s (job %s, log: %s)", i, len(tasks), task.label, job.job_id,
                     job.paths.stderr)
        errors: list[list[str | None]] = []
        try:
            for i, (job, task) in enumerate(zip(jobs, tasks)):
                try:
                    errors.append(job.result())
                except Exception as err:  # noqa: BLE001 — the job ended outside the task: killed, timed out
                    errors.append([f"job {job.job_id} failed: {_job_failure(err)}; see {job.paths.stderr}"]
                                  * task.size)
                _report_end(i, tasks, errors[-1], time.perf_counter() - start)
        except BaseException:
            for job in jobs[len(errors):]:
                job.cancel(check=False)
            raise
        return errors


def _job_failure(err: Exception) -> str:
    """What ended a job without its task's answer, in one line: the exception that submitit's
    ``FailedJobError`` traces (the last line of its trace between dashed lines), else the first two lines
    of the message (``UncompletedJobError``: the job and its state, e.g. ``TIMEOUT``)."""
    parts = str(err).split("\n" + "-" * 22 + "\n")
    if len(parts) == 3 and parts[1].strip():
        return parts[1].strip().splitlines()[-1]
    return " ".join(str(err).strip().splitlines()[:2]) or type(err).__name__
