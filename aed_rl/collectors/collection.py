"""Scripted-expert demonstrations -> an on-disk dataset (what ``aed-rl collect`` runs).

Experts run through the TorchRL envs with ``env.rollout``; only successful
episodes are kept, each recorded a few steps past its first success (so the
final approach is in the data). Episodes are collected in
worker processes with one torch thread each (two 2-thread processes on two
cores thrash) and written by the parent through the public
:class:`aed_rl.data.DatasetWriter`: collectors know the writer's API, never
the storage format.

With ``action_noise`` the experts' actions are executed with Gaussian noise
while their clean actions are recorded (DART, Laskey et al. 2017): the
episodes then visit states a little off the experts' own paths, labelled
with the experts' corrections, which is what an imitating policy meets in
closed loop once it drifts.
"""
from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from aed_rl.collectors._arguments import check_int
from aed_rl.collectors.instructions import METAWORLD_INSTRUCTIONS
from aed_rl.collectors.registry import arm_mask, make_env, make_expert, resolve_tasks
from aed_rl.collectors.workers import worker_pool
from aed_rl.data import DatasetManifest, DatasetWriter, step_schema
from aed_rl.files import exclusive_directory, require_free_space
from aed_rl.keys import ACTION_KEY, IMAGE_KEY, NEXT_SUCCESS_KEY, REWARD_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["collect_demonstrations", "CollectConfig", "CollectionReport", "POST_SUCCESS_STEPS"]

#: Expert steps recorded after an episode's first success, by default.
POST_SUCCESS_STEPS = 5


@dataclass(frozen=True)
class CollectConfig:
    """What ``aed-rl collect`` collects (:func:`collect_demonstrations`, which checks the values): the keys of an
    ``aed-rl collect --config`` file.

    Attributes:
        tasks: task names or groups.
        episodes: expert episodes attempted per task.
        out: the new dataset's directory.
        image_size: the side of each camera view.
        max_steps: the env's step limit (unset: the env's own).
        post_success_steps: steps recorded after the first success.
        action_noise: the std of Gaussian noise on the executed expert actions; the clean ones are recorded (DART).
        seed: the collection seed.
        workers: processes (unset: one per core; in this process below 20 episodes).
    """

    tasks: tuple[str, ...] = ("mt10",)
    episodes: int = 10
    out: str = ""
    image_size: int = 64
    max_steps: int | None = None
    post_success_steps: int = POST_SUCCESS_STEPS
    action_noise: float = 0.0
    seed: int = 0
    workers: int | None = None

_ROW_KEYS = (IMAGE_KEY, STATE_KEY, ACTION_KEY, SUCCESS_KEY, REWARD_KEY, NEXT_SUCCESS_KEY)
#: Below this many episodes in all, ``workers=None`` collects in this process.
_MIN_EPISODES_FOR_WORKERS = 20


@dataclass(frozen=True)
class _Job:
    task: str
    task_id: int
    episodes: tuple[int, ...]
    seed: int
    image_size: int
    max_steps: int | None
    post_success_steps: int
    action_noise: float = 0.0


@dataclass
class CollectionReport:
    """What a collection produced.

    Attributes:
        manifest: the written dataset's manifest.
        attempted / succeeded: expert episodes per task.
        env_steps: env steps taken, failed episodes included.
        seconds: wall-clock time of the collection.
        storage_bytes: size of the step files (every episode at its step limit), checked free before collecting.
    """

    manifest: DatasetManifest
    attempted: dict[str, int] = field(default_factory=dict)
    succeeded: dict[str, int] = field(default_factory=dict)
    env_steps: int = 0
    seconds: float = 0.0
    storage_bytes: int = 0

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / max(self.seconds, 1e-9)

    def table(self) -> str:
        """Per-task expert success, one line each, then the totals."""
        lines = [f"{task:28s} {self.succeeded[task]:4d}/{self.attempted[task]:<4d} "
                 f"({100 * self.succeeded[task] / max(self.attempted[task], 1):5.1f} %)" for task in self.attempted]
        total_ok, total = sum(self.succeeded.values()), sum(self.attempted.values())
        lines.append(f"{'all':28s} {total_ok:4d}/{total:<4d} ({100 * total_ok / max(total, 1):5.1f} %)   "
                     f"{self.env_steps} env steps in {self.seconds:.1f} s = {self.steps_per_second:.0f} steps/s "
                     f"(with rendering), {self.manifest.num_steps} steps kept")
        return "\n".join(lines)


def _episode_seed(seed: int, task_id: int, episode: int) -> int:
    return int(np.random.SeedSequence([seed, task_id, episode]).generate_state(1)[0])


# One env per worker process, reused while consecutive jobs share a task.
_worker_env: tuple[tuple, object] | None = None


def _env_for(job: _Job):
    global _worker_env
    key = (job.task, job.image_size, job.max_steps, job.post_success_steps)
    if _worker_env is None or _worker_env[0] != key:
        _close_worker_env()
        _worker_env = (key, (make_env(job.task, image_size=job.image_size, max_steps=job.max_steps,
                                      post_success_steps=job.post_success_steps), make_expert(job.task)))
    return _worker_env[1]


def _close_worker_env() -> None:
    global _worker_env
    if _worker_env is not None:
        _worker_env[1][0].close()
        _worker_env = None


#: Where a noisy rollout keeps the expert's clean action (the one recorded).
_CLEAN_ACTION_KEY = "expert_action"


def _with_action_noise(expert, std: float, low: torch.Tensor, high: torch.Tensor, generator: torch.Generator):
    """``expert`` whose action is executed plus ``N(0, std^2)`` noise, clipped to ``[low, high]``;
    the clean action stays under :data:`_CLEAN_ACTION_KEY`."""
    def act(td):
        clean = expert(td).get(ACTION_KEY)
        td.set(_CLEAN_ACTION_KEY, clean)
        noise = std * torch.randn(clean.shape, generator=generator, dtype=clean.dtype)
        return td.set(ACTION_KEY, torch.maximum(torch.minimum(clean + noise, high), low))
    return act


def _run_job(job: _Job) -> list[tuple[int, dict[str, np.ndarray] | None]]:
    """Rolls out the job's episodes; per episode ``(steps, rows or None if failed)``."""
    env, expert = _env_for(job)
    out = []
    for episode in job.episodes:
        seed = _episode_seed(job.seed, job.task_id, episode)
        env.set_seed(seed)
        policy = expert
        if job.action_noise:
            spec = env.action_spec
            policy = _with_action_noise(expert, job.action_noise, spec.low, spec.high,
                                        torch.Generator().manual_seed(seed))
        with torch.no_grad():
            rollout = env.rollout(env.max_steps + job.post_success_steps, policy, break_when_any_done=True)
        ok = bool(rollout.get(("next", SUCCESS_KEY)).any())
        if job.action_noise:
            rollout.set(ACTION_KEY, rollout.get(_CLEAN_ACTION_KEY))
        rollout.set(REWARD_KEY, rollout.get(("next", "reward")).reshape(-1))
        rows = {str(key): rollout.get(key).numpy() for key in _ROW_KEYS} if ok else None
        out.append((rollout.shape[0], rows))
    return out


def _init_worker() -> None:
    torch.set_num_threads(1)


def _probe_dims(task: str, image_size: int, max_steps: int | None) -> dict:
    env = make_env(task, image_size=image_size, max_steps=max_steps)
    dims = dict(action_dim=env.action_spec.shape[-1], state_dim=env.observation_spec[STATE_KEY].shape[-1],
                cameras=list(env.cameras), instruction=env.instruction, max_steps=env.max_steps)
    env.close()
    return dims


def _row_bytes(manifest: DatasetManifest) -> int:
    """Bytes one step row takes in the dataset's step files."""
    return sum(dtype.itemsize * math.prod(shape) for dtype, shape in step_schema(manifest).values())


def _check_arguments(episodes_per_task, image_size, max_steps, post_success_steps, action_noise, seed,
                     workers) -> None:
    """Raise ``ValueError`` naming the first argument of :func:`collect_demonstrations` out of its range."""
    what = "collect_demonstrations"
    for name, value, least in (("episodes_per_task", episodes_per_task, 1), ("image_size", image_size, 1),
                               ("post_success_steps", post_success_steps, 0), ("seed", seed, 0)):
        check_int(what, name, value, least)
    check_int(what, "max_steps", max_steps, 1, optional=True)
    check_int(what, "workers", workers, 1, optional=True)
    if not (isinstance(action_noise, (int, float)) and 0 <= action_noise < math.inf):
        raise ValueError(f"{what}: action_noise must be a finite float >= 0, got {action_noise!r}")


def collect_demonstrations(
    tasks: str | Sequence[str],
    episodes_per_task: int,
    path: str | Path,
    *,
    image_size: int = 64,
    max_steps: int | None = None,
    post_success_steps: int = POST_SUCCESS_STEPS,
    action_noise: float = 0.0,
    seed: int = 0,
    workers: int | None = None,
    progress: bool = True,
) -> CollectionReport:
    """Runs the scripted experts and writes their successful episodes to ``path``.

    The directory is locked for the length of the collection (a second writer is refused), and the
    space its step files take at most (every episode at its step limit) is checked free before the
    first rollout. A collection that stops early leaves a directory without ``manifest.json``:
    it never loads, and a new collection there is refused until it is deleted.

    Args:
        tasks: task names or groups (``"mt10"``, ``"reach-v3,push-v3"``, a list;
            see :func:`~aed_rl.collectors.registry.resolve_tasks`). All tasks
            must share action and state sizes (one suite per dataset).
        episodes_per_task: expert episodes attempted per task (each with its
            own seeded task variation); the failed ones are dropped.
        path: a new dataset directory.

    Keyword Args:
        image_size: side of each camera view (default 64).
        max_steps: env step limit (``None``: the env's default).
        post_success_steps: expert steps recorded after the first success (default
            :data:`POST_SUCCESS_STEPS`).
        action_noise: std of the Gaussian noise added to the executed expert actions (clipped to the
            action bounds); the recorded actions stay the clean ones (DART; default 0: none).
        seed: collection seed (episode ``e`` of task ``i`` uses a seed derived from ``(seed, i, e)``).
        workers: processes (default: one per core, or this process alone for
            fewer than 20 episodes in all; 1 runs in this process).
        progress: show a tqdm progress bar.

    Returns:
        a :class:`CollectionReport` (per-task expert success, throughput).

    Raises:
        ValueError: an argument out of range, tasks of different suites, ``path`` holding a dataset or an
            interrupted collection, ``path`` in use by another collection
            (:class:`~aed_rl.files.DirectoryBusy`), or no expert episode succeeded (nothing is saved).
        DiskFull: the step files would not fit on ``path``'s file system.
        WorkerDied: a worker process died (a crash outside Python).

    Examples:
        >>> import tempfile
        >>> report = collect_demonstrations("point_mass-easy", 2, tempfile.mkdtemp() + "/pm",
        ...                                 image_size=16, workers=1, progress=False)
        >>> report.attempted
        {'point_mass-easy': 2}
    """
    tasks = resolve_tasks(tasks)
    _check_arguments(episodes_per_task, image_size, max_steps, post_success_steps, action_noise, seed, workers)
    start = time.perf_counter()
    dims = _suite_dims(tasks, image_size, max_steps)  # refused before anything is written
    path = Path(path)
    with exclusive_directory(path, "aed-rl collect"):
        return _collect(tasks, dims, episodes_per_task, path, image_size=image_size, max_steps=max_steps,
                        post_success_steps=post_success_steps, action_noise=action_noise, seed=seed,
                        workers=workers, progress=progress, start=start)


def _suite_dims(tasks: list[str], image_size: int, max_steps: int | None) -> list[dict]:
    """Each task's sizes, cameras and step limit; ``ValueError`` unless all share action and state sizes."""
    # Every Meta-World task has the same sizes, cameras and step limit: build one env for them all.
    first_mw = next((t for t in tasks if t in METAWORLD_INSTRUCTIONS), None)
    mw_dims = _probe_dims(first_mw, image_size, max_steps) if first_mw else None
    dims = [dict(mw_dims, instruction=METAWORLD_INSTRUCTIONS[t]) if t in METAWORLD_INSTRUCTIONS
            else _probe_dims(t, image_size, max_steps) for t in tasks]
    for task, d in zip(tasks, dims):
        if (d["action_dim"], d["state_dim"]) != (dims[0]["action_dim"], dims[0]["state_dim"]):
            raise ValueError(f"collect_demonstrations: {task!r} has action/state dims "
                             f"{d['action_dim']}/{d['state_dim']}"
                             f" but {tasks[0]!r} has {dims[0]['action_dim']}/{dims[0]['state_dim']}; "
                             "collect one suite per dataset")
    return dims


def _collect(tasks: list[str], dims: list[dict], episodes_per_task: int, path: Path, *, image_size: int,
             max_steps: int | None, post_success_steps: int, action_noise: float, seed: int, workers: int | None,
             progress: bool, start: float) -> CollectionReport:
    """:func:`collect_demonstrations` once its arguments and tasks are checked and ``path`` is locked."""
    # an episode is rolled out for at most its env's step limit plus the post-success steps
    capacity = episodes_per_task * sum(d["max_steps"] + post_success_steps for d in dims)
    writer = DatasetWriter(path, tasks=tasks, instructions=[d["instruction"] for d in dims],
                           cameras=dims[0]["cameras"], image_size=image_size, action_dim=dims[0]["action_dim"],
                           state_dim=dims[0]["state_dim"], arm_mask=arm_mask(tasks[0], dims[0]["action_dim"]),
                           capacity=capacity, rewards=True)
    # The step files are memory-mapped sparse files: on a full disk a write into them kills the
    # process with SIGBUS, without a message. Refuse up front instead.
    storage_bytes = capacity * _row_bytes(writer.manifest)
    require_free_space(path, storage_bytes, f"collecting {len(tasks)} x {episodes_per_task} episodes")
    chunk = min(episodes_per_task, 5)
    jobs = [_Job(task, i, tuple(range(e, min(e + chunk, episodes_per_task))), seed, image_size, max_steps,
                 post_success_steps, action_noise)
            for i, task in enumerate(tasks) for e in range(0, episodes_per_task, chunk)]
    if workers is None:
        # A spawned worker costs seconds of start-up (imports, GL context): small jobs run here.
        few = len(tasks) * episodes_per_task < _MIN_EPISODES_FOR_WORKERS
        workers = 1 if few else min(os.cpu_count() or 1, len(jobs))
    report = CollectionReport(manifest=writer.manifest, attempted=dict.fromkeys(tasks, 0),
                              succeeded=dict.fromkeys(tasks, 0), storage_bytes=storage_bytes)
    bar = tqdm(total=len(tasks) * episodes_per_task, desc="collect", unit="ep", disable=not progress)
    with ExitStack() as stack:
        stack.callback(bar.close)
        if workers == 1:
            stack.callback(_close_worker_env)
            results = map(_run_job, jobs)
        else:
            pool = stack.enter_context(worker_pool(workers, "collect_demonstrations", _init_worker))
            results = pool.map(_run_job, jobs)  # ordered: the dataset does not depend on timing
        for job, episodes in zip(jobs, results):
            for steps, rows in episodes:
                report.attempted[job.task] += 1
                report.env_steps += steps
                if rows is not None:
                    report.succeeded[job.task] += 1
                    episode = TensorDict({key: torch.from_numpy(rows[str(key)]) for key in _ROW_KEYS},
                                         batch_size=[steps])
                    writer.add_episode(episode, job.task_id)
            bar.update(len(episodes))
            bar.set_postfix(kept=sum(report.succeeded.values()))
    if not writer.manifest.episodes:
        raise ValueError(f"collect_demonstrations: the experts solved none of {report.attempted} episodes "
                         f"within {dims[0]['max_steps']} steps; nothing saved")
    report.manifest = writer.close(
        {t: {"attempted": report.attempted[t], "succeeded": report.succeeded[t]} for t in tasks}
    )
    report.seconds = time.perf_counter() - start
    return report
