"""Success rates of a policy on unseen task variations: ``evaluate`` (and the rollouts' videos).

Each process steps ``envs`` copies of a task's TorchRL env in lockstep (a
:class:`~aed_rl.collectors.batched_env.BatchedEnv` with an ``InitTracker``, so
:class:`~aed_rl.modules.AEDPolicy` starts a fresh history — and replans — in
the row of every slot that starts an episode), one policy call per step for
all of them; a slot whose episode ends (at the first success or the env's
step limit) starts the next episode of the task's queue with its own seed.
``envs=1`` is the sequential path (:func:`run_episode`, one ``env.rollout``
per episode) step for step. An episode whose env raises (MuJoCo
instability, a ``mujoco.FatalError``), or whose policy returns a NaN or
infinite action (refused before it reaches the simulator), counts as a
failure with its reason recorded; its env is rebuilt and the batch goes on (a
policy that raises fails every episode of the batch then running).
A policy whose action, state or image sizes differ from a task's env is
refused (``ValueError``) before its first episode of that task.

Unseen variations: Meta-World envs are built with ``task_set_seed=1``
(:data:`EVAL_TASK_SET_SEED`; collection uses the benchmark's set 0), and every
episode seeds its env from ``(seed, task, episode)`` on a stream of its own
(:func:`evaluation_seed`), distinct from the collection's per-episode seeds —
so dm_control episodes, which have no variation sets, start from unseen
initial states too. (For ``reach-v3`` the nearest pair of set-0 and set-1
variations differs by 2.3 cm in object/goal position.) The policy's own
randomness is seeded on a forked torch RNG from the seeds of the episodes
the batch runs (each episode's own seed when ``envs=1``), so results do not
depend on the worker count, and the caller's RNG is untouched.
That also lets an interrupted evaluation resume where it stopped
(:mod:`~aed_rl.collectors.episode_log`); without ``resume``, an ``out_dir``
holding an earlier evaluation's episodes is refused, never wiped, and a second
evaluation into one ``out_dir`` is refused while the first runs.
"""
from __future__ import annotations

import logging
import math
import time
import warnings
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import as_completed
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, InitTracker, Transform, TransformedEnv
from tqdm.auto import tqdm

from aed_rl.collectors.success import TaskResult, summarize, write_results
from aed_rl.collectors._arguments import check_int
from aed_rl.collectors.batched_env import BatchedEnv, EpisodeStart, batched_rollouts, error_message
from aed_rl.collectors.episode_log import EPISODE_LOG_NAME, EpisodeLog
from aed_rl.collectors.registry import make_env, resolve_tasks
from aed_rl.collectors.video import write_video
from aed_rl.collectors.workers import worker_pool
from aed_rl.devices import resolve_device
from aed_rl.files import exclusive_directory
from aed_rl.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["evaluate", "evaluation_env", "evaluation_seed", "run_episode", "EpisodeRecord", "EVAL_TASK_SET_SEED",
           "FiniteActionCheck", "PolicyMismatch"]

logger = logging.getLogger(__name__)

#: Meta-World variation set used for evaluation (collection uses set 0).
EVAL_TASK_SET_SEED = 1
#: Envs per process of :func:`evaluate` and ``aed-rl eval --envs``: 4, the fastest per step measured
#: (``docs/benchmarks.md``, "Batched evaluation"). N > 1 draws the policy's noise per batch, so its episodes
#: are other samples of the same policy; on 200 MT10 episodes of a trained checkpoint the batched and the
#: sequential evaluation agreed (exact McNemar p = 0.42). ``envs=1`` is the sequential path.
DEFAULT_ENVS = 4
#: Entropy word that separates evaluation seeds from the collection's ``(seed, task_id, episode)`` ones.
_EVAL_STREAM = 0x65A1

Policy = Callable[[TensorDictBase], TensorDictBase]


def evaluation_seed(seed: int, task: str, episode: int) -> int:
    """Env seed of evaluation episode ``episode`` of ``task`` (independent of the task list's order).

    Examples:
        >>> evaluation_seed(0, "reach-v3", 0) == evaluation_seed(0, "reach-v3", 0) != evaluation_seed(0, "reach-v3", 1)
        True
    """
    entropy = [seed, zlib.crc32(task.encode()), episode, _EVAL_STREAM]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


@dataclass
class EpisodeRecord:
    """One evaluation episode.

    Attributes:
        task / episode / seed: which episode, and the env seed it ran with.
        success: whether the task was solved before the step limit.
        length: env steps taken (``None`` if the episode raised).
        error: ``"ExceptionType: message"`` if the env or policy raised.
        video: path of the episode's video, if one was written.
    """

    task: str
    episode: int
    seed: int
    success: bool = False
    length: int | None = None
    error: str | None = None
    video: str | None = None


@dataclass(frozen=True)
class _Job:
    task: str
    episodes: tuple[int, ...]
    seed: int
    task_set_seed: int
    max_steps: int | None
    env_kwargs: dict[str, object]
    video_episodes: int
    video_dir: str | None


def _policy_for(policy: nn.Module | Callable[[str], Policy], task: str) -> Policy:
    return policy if isinstance(policy, nn.Module) else policy(task)


class PolicyMismatch(ValueError):
    """The policy's action, state or image sizes are not the env's."""


def _check_fits(policy: Policy, env: EnvBase, task: str) -> None:
    """Raise :class:`PolicyMismatch` when ``policy`` (its ``action_dim``, ``state_dim``, ``image_size`` and
    ``cameras``, those it has: :func:`~aed_rl.trainers.load_policy` sets them all) does not fit ``env``."""
    sizes = {"action size": (getattr(policy, "action_dim", None), lambda: env.action_spec.shape[-1]),
             "state size": (getattr(policy, "state_dim", None), lambda: env.observation_spec[STATE_KEY].shape[-1])}
    if getattr(policy, "image_size", None) is not None and getattr(policy, "cameras", None) is not None:
        size = policy.image_size
        sizes["image shape"] = ((3, size, len(policy.cameras) * size),
                                lambda: tuple(env.observation_spec[IMAGE_KEY].shape[-3:]))
    for name, (wanted, found) in sizes.items():
        if wanted is not None and wanted != found():
            raise PolicyMismatch(f"evaluate: the policy was trained with {name} {wanted}, but the env of {task!r} "
                                 f"has {found()}; evaluate it on tasks of the suite it was trained on")


class FiniteActionCheck(Transform):
    """Raises ``ValueError`` on a NaN or infinite ``action_key`` before it reaches the simulator."""

    def __init__(self, action_key=ACTION_KEY) -> None:
        super().__init__()
        self.action_key = action_key

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is not None and not torch.isfinite(action).all():
            raise ValueError(f"the policy returned a non-finite action {action.tolist()}")
        return tensordict


def evaluation_env(task: str, *, task_set_seed: int = EVAL_TASK_SET_SEED, max_steps: int | None = None,
                   env_factory: Callable[..., EnvBase] = make_env, **env_kwargs) -> tuple[EnvBase, int]:
    """``(env, step limit)`` of ``task`` as :func:`evaluate` builds it: with an ``InitTracker`` and a
    :class:`FiniteActionCheck`."""
    env, limit = _task_env(task, task_set_seed, max_steps, env_factory, env_kwargs)
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    env.append_transform(InitTracker())
    env.append_transform(FiniteActionCheck())
    return env, limit


def run_episode(env: EnvBase, policy: Policy, limit: int, seed: int) -> TensorDictBase:
    """One episode ``[T]`` (``env.rollout``) with the env and the policy's own randomness seeded by ``seed``.

    The policy's randomness (flow-matching noise) is seeded on a forked RNG: an episode gives the
    same result in any order, in any worker, and the caller's torch RNG is left alone.
    """
    env.set_seed(seed)
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(seed)
        return env.rollout(limit, policy, break_when_any_done=True)


def _failed(task: str, episode: EpisodeStart, error: str) -> EpisodeRecord:
    warnings.warn(f"evaluate: {task} episode {episode.key} failed: {error}", RuntimeWarning, stacklevel=3)
    return EpisodeRecord(task, episode.key, episode.seed, error=error)


def _run_job(job: _Job, policy: nn.Module | Callable[[str], Policy], env_factory: Callable[..., EnvBase],
             envs: int) -> Iterator[EpisodeRecord]:
    """The job's episodes on a :class:`BatchedEnv` of ``envs`` slots, one record each as it ends.

    One policy call per step for all slots (:func:`~aed_rl.collectors.batched_env.batched_rollouts`):
    results depend on ``envs`` but not on the worker, and ``envs=1`` gives each episode what
    :func:`run_episode` gives it.
    """
    task_policy = _policy_for(policy, job.task)
    queue = [EpisodeStart(evaluation_seed(job.seed, job.task, e), job.video_dir is not None and e < job.video_episodes,
                          key=e) for e in job.episodes]
    built = []
    while queue and not built:  # an env that does not build fails the episode it was built for, as sequentially
        try:
            built = [_task_env(job.task, job.task_set_seed, job.max_steps, env_factory, job.env_kwargs)]
        except Exception as err:  # noqa: BLE001
            yield _failed(job.task, queue.pop(0), error_message(err))
    if not queue:
        return
    try:
        limit = built[0][1]

        def make() -> EnvBase:  # the env built to read the limit first, then new ones
            return (built.pop() if built else _task_env(job.task, job.task_set_seed, job.max_steps, env_factory,
                                                        job.env_kwargs))[0]

        env = TransformedEnv(BatchedEnv(make, min(envs, len(queue)), queue, max_steps=limit), InitTracker())
    except Exception as err:  # noqa: BLE001 — no env, no episode: each fails with the reason
        for episode in queue:
            yield _failed(job.task, episode, error_message(err))
        return

    def keys(episode: EpisodeStart) -> list:
        return [("next", SUCCESS_KEY)] + ([IMAGE_KEY, ("next", IMAGE_KEY)] if episode.every_frame else [])

    try:
        _check_fits(task_policy, env.base_env.envs[0], job.task)
        if SUCCESS_KEY not in env.base_env.observation_spec.keys(True):
            raise ValueError(f"evaluate: the env writes no {SUCCESS_KEY!r} flag (bool) into its observations")
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            for end in batched_rollouts(env, task_policy, keys):
                episode = end.episode
                if end.error is not None:
                    yield _failed(job.task, episode, end.error)
                    continue
                rollout = end.rollout
                success = bool(rollout.get(("next", SUCCESS_KEY)).any())
                record = EpisodeRecord(job.task, episode.key, episode.seed, success, rollout.shape[0])
                if episode.every_frame:
                    frames = torch.cat([rollout.get(IMAGE_KEY), rollout.get(("next", IMAGE_KEY))[-1:]])
                    name = Path(job.video_dir) / f"{job.task}_episode{episode.key:03d}"
                    # small renders are upscaled (nearest neighbour) to at least 128 px high
                    record.video = str(write_video(frames, name, scale=max(1, 128 // frames.shape[-2])))
                yield record
    finally:
        _close_quietly(env)


def _task_env(task: str, task_set_seed: int, max_steps: int | None, env_factory: Callable[..., EnvBase],
              env_kwargs: Mapping) -> tuple[EnvBase, int]:
    """``(env, step limit)`` of ``task`` as ``env_factory`` builds it."""
    env = env_factory(task, task_set_seed=task_set_seed, max_steps=max_steps, **env_kwargs)
    limit = max_steps or getattr(env, "max_steps", None)
    if limit is None:
        env.close()
        raise ValueError(f"evaluate: the env of {task!r} has no max_steps attribute; pass max_steps")
    return env, limit


def _close_quietly(env: EnvBase) -> None:
    try:
        env.close()
    except Exception:  # noqa: BLE001 — an env that just raised may not close cleanly either
        pass


# -- worker processes (one torch thread each: two 2-thread processes thrash on 2 cores) ---------------
_worker: dict = {}


def _init_worker(policy, env_factory, envs, device) -> None:
    torch.set_num_threads(1)
    _worker.update(policy=policy if device is None else policy.to(device), env_factory=env_factory, envs=envs)


def _run_job_in_worker(job: _Job) -> list[EpisodeRecord]:
    return list(_run_job(job, _worker["policy"], _worker["env_factory"], _worker["envs"]))


def evaluate(
    policy: nn.Module | Callable[[str], Policy],
    tasks: str | Sequence[str],
    episodes_per_task: int,
    *,
    out_dir: str | Path | None = None,
    seed: int = 0,
    task_set_seed: int = EVAL_TASK_SET_SEED,
    max_steps: int | None = None,
    video_episodes: int = 0,
    workers: int = 1,
    envs: int = DEFAULT_ENVS,
    progress: bool = True,
    resume: bool = False,
    env_kwargs: Mapping | None = None,
    policy_settings: Mapping | None = None,
    env_factory: Callable[..., EnvBase] = make_env,
    device: str | torch.device | None = None,
    reuse: Sequence[str | Path] = (),
) -> dict:
    """Roll ``policy`` out on every task and report success with 95 % Wilson intervals.

    Args:
        policy: a TorchRL policy (an ``nn.Module`` mapping the env's tensordict
            to one with ``ACTION_KEY``, e.g. :class:`~aed_rl.modules.AEDPolicy`),
            used for every task; or a factory ``task -> policy`` such as
            :func:`~aed_rl.collectors.make_expert`.
        tasks: task names or groups (see :func:`~aed_rl.collectors.resolve_tasks`).
        episodes_per_task: evaluation episodes per task.

    Keyword Args:
        out_dir: where ``results.json`` and ``results.md`` (and ``videos/``) go; ``None`` writes nothing.
            Finished episodes are logged to ``episodes.jsonl`` there as they end.
        seed: evaluation seed (episode ``e`` of task ``T`` runs with :func:`evaluation_seed` ``(seed, T, e)``).
        task_set_seed: Meta-World variation set (default :data:`EVAL_TASK_SET_SEED`, unseen in collection).
        max_steps: step limit per episode (``None``: the env's, Meta-World 500, dm_control 200).
        video_episodes: videos of the first this-many episodes of each task (needs ``out_dir``):
            ``videos/{task}_episode{e:03d}.mp4`` (``.gif`` without the ``[video]`` extra), both
            camera views side by side.
        workers: processes, each with one torch thread and its own copy of the policy
            (``policy`` and ``env_factory`` must pickle); 1 runs in this process.
        envs: envs stepped in lockstep in each process (a :class:`~aed_rl.collectors.batched_env.BatchedEnv`
            of one task), with one policy call per step for all of them. Results are reproducible for a
            fixed ``envs`` (the policy's noise is seeded from the episodes the slots run); ``envs=1`` gives
            each episode exactly what :func:`run_episode` gives it.
        progress: show a tqdm progress bar.
        resume: skip the episodes that ``out_dir``'s ``episodes.jsonl`` already holds (same
            settings, else ``ValueError``), and count the wall time they took in ``seconds``. With
            ``envs > 1`` a task not finished runs again from its first episode (its batches'
            noise depends on which episodes share them), so the results equal an uninterrupted run's.
            Without it, an ``out_dir`` whose log holds episodes is refused.
        env_kwargs: more keyword arguments of ``env_factory`` (e.g. ``image_size``).
        policy_settings: which policy this is and how it was set up when that is not its default (e.g.
            ``{"checkpoint_sha256": ..., "execute_steps": 4}``): recorded in ``settings``, so a resumed
            log must match.
        env_factory: ``(task, *, task_set_seed, max_steps, **env_kwargs) -> EnvBase`` (default
            :func:`~aed_rl.collectors.make_env`); its envs must write ``("next", SUCCESS_KEY)``.
        device: where an ``nn.Module`` policy runs (:func:`~aed_rl.devices.resolve_device`), moved there in
            this process or in each worker (send it on the CPU); ``None``: where it is. The envs stay on the CPU.
        reuse: earlier evaluation directories *of this same policy*. A new evaluation (nothing logged in
            ``out_dir`` yet) takes those of its episodes that one of them ran (a sequential one under the same
            settings but for the tasks, episodes and videos; the one that holds the most:
            :meth:`~aed_rl.collectors.episode_log.EpisodeLog.covered_by`), logs them as its own and runs
            only the rest.

    Returns:
        :func:`~aed_rl.collectors.success.summarize`'s dict (``tasks``, ``mean_success_rate``,
        ``pooled_ci95``, ``episodes``) plus ``records`` (one :class:`EpisodeRecord` dict per
        episode), ``settings``, ``env_steps``, ``seconds`` and ``env_steps_per_second``.

    Raises:
        ValueError: an argument out of range; ``out_dir`` holding an earlier evaluation's episodes
            (without ``resume``) or episodes logged under other settings (with it); ``out_dir`` in use
            by another evaluation (:class:`~aed_rl.files.DirectoryBusy`); a policy that does not fit a
            task's env (:class:`PolicyMismatch`).
        WorkerDied: a worker process died (a crash outside Python).

    Examples:
        >>> from aed_rl.collectors import make_expert
        >>> out = evaluate(make_expert, "point_mass-easy", 2, env_kwargs={"image_size": 16}, progress=False)
        >>> out["tasks"]["point_mass-easy"]["episodes"], len(out["tasks"]["point_mass-easy"]["ci95"])
        (2, 2)
    """
    tasks = resolve_tasks(tasks)
    for name, value, least in (("episodes_per_task", episodes_per_task, 1), ("workers", workers, 1), ("envs", envs, 1),
                               ("video_episodes", video_episodes, 0), ("seed", seed, 0),
                               ("task_set_seed", task_set_seed, 0)):
        check_int("evaluate", name, value, least)
    check_int("evaluate", "max_steps", max_steps, 1, optional=True)
    if video_episodes and out_dir is None:
        raise ValueError("evaluate: video_episodes > 0 needs an out_dir to write the videos to")
    if not isinstance(policy, nn.Module) and not callable(policy):
        raise TypeError(f"evaluate: policy must be an nn.Module or a factory task -> policy, "
                        f"got {type(policy).__name__}")
    if resume and out_dir is None:
        raise ValueError("evaluate: resume=True needs the out_dir whose episodes.jsonl to resume from")
    device = None if device is None or not isinstance(policy, nn.Module) else resolve_device(device)
    start = time.perf_counter()
    settings = dict(tasks=tasks, episodes_per_task=episodes_per_task, seed=seed, task_set_seed=task_set_seed,
                    max_steps=max_steps, env_kwargs=dict(env_kwargs or {}))
    if envs != 1:  # a batch's records depend on its size; sequential logs (envs=1) from before it keep resuming
        settings["envs"] = envs
    if policy_settings:  # only when given: the logs of default evaluations keep resuming
        settings["policy_settings"] = dict(policy_settings)
    with ExitStack() as stack:
        log = None
        if out_dir is not None:
            stack.enter_context(exclusive_directory(out_dir, "aed-rl eval"))
            log = EpisodeLog(Path(out_dir) / EPISODE_LOG_NAME, dict(settings, video_episodes=video_episodes))
            if not resume and (earlier := log.held()):
                raise ValueError(f"{log.path} holds {earlier} episodes of an earlier evaluation: resume it "
                                 "(--resume, resume=True) or evaluate into another out dir (--out)")
        logged, earlier_seconds = log.load() if resume else ([], 0.0)
        if log is not None and not logged and reuse:
            logged, earlier_seconds, source = log.covered_by(reuse)
            if source is not None:
                logger.info("evaluate: %d episodes taken from %s, which ran them", len(logged), source)
        if envs > 1:  # a task's episodes share batches, so its episodes depend on one another
            logged = _whole_tasks(logged, episodes_per_task)
        if log is not None:
            log.start(logged, earlier_seconds)
        records = [EpisodeRecord(**record) for record in logged]
        done = {(r.task, r.episode) for r in records}
        remaining = {task: [e for e in range(episodes_per_task) if (task, e) not in done] for task in tasks}
        video_dir = str(Path(out_dir) / "videos") if video_episodes else None
        # One env per job (a Meta-World env takes ~1 s to build): in-process, one job per task; with
        # workers, about four jobs per worker so that they finish together. A batch (envs > 1) runs a
        # whole task, so its episodes do not depend on the number of workers.
        left = sum(map(len, remaining.values()))
        chunk = episodes_per_task if workers == 1 or envs > 1 else math.ceil(left / (4 * workers))
        chunk = max(1, min(episodes_per_task, chunk))
        jobs = [_Job(task, tuple(episodes[i:i + chunk]), seed, task_set_seed, max_steps,
                     settings["env_kwargs"], video_episodes, video_dir)
                for task, episodes in remaining.items() for i in range(0, len(episodes), chunk)]
        bar = tqdm(total=len(tasks) * episodes_per_task, initial=len(records), desc="evaluate", unit="ep",
                   disable=not progress)
        stack.callback(bar.close)
        if workers == 1 or not jobs:  # nothing left to run after a resume: no pool
            policy = policy if device is None else policy.to(device)
            batches = ([record] for job in jobs for record in _run_job(job, policy, env_factory, envs))
        else:
            pool = stack.enter_context(worker_pool(min(workers, len(jobs)), "evaluate", _init_worker,
                                                   (policy, env_factory, envs, device)))
            batches = (future.result() for future in as_completed([pool.submit(_run_job_in_worker, job)
                                                                   for job in jobs]))
        for batch in batches:
            records.extend(batch)
            if log is not None:
                log.append([asdict(r) for r in batch], earlier_seconds + time.perf_counter() - start)
            bar.update(len(batch))
            bar.set_postfix(success=f"{sum(r.success for r in records)}/{len(records)}")
        seconds = earlier_seconds + time.perf_counter() - start
        return _summary(records, tasks, episodes_per_task, settings, workers, envs, seconds, out_dir)


def _whole_tasks(records: list[dict], episodes_per_task: int) -> list[dict]:
    """The logged ``records`` of the tasks whose every episode is logged (a batched evaluation resumes
    the others from their first episode, as an uninterrupted one ran them)."""
    logged = Counter(record["task"] for record in records)
    return [record for record in records if logged[record["task"]] == episodes_per_task]


def _summary(records: list[EpisodeRecord], tasks: list[str], episodes_per_task: int, settings: dict,
             workers: int, envs: int, seconds: float, out_dir: str | Path | None) -> dict:
    """The results of the finished ``records`` (written to ``out_dir`` when given)."""
    order = {task: i for i, task in enumerate(tasks)}
    records.sort(key=lambda r: (order[r.task], r.episode))
    results = [TaskResult(task, successes=sum(r.success for r in records if r.task == task), episodes=episodes_per_task,
                          lengths=[r.length for r in records if r.task == task and r.length is not None],
                          failures=[f"episode {r.episode}: {r.error}" for r in records if r.task == task and r.error])
               for task in tasks]
    env_steps = sum(r.length or 0 for r in records)
    summary = summarize(results)
    summary.update(
        records=[asdict(r) for r in records],
        settings=dict(settings, workers=workers, envs=envs),
        env_steps=env_steps, seconds=seconds, env_steps_per_second=env_steps / max(seconds, 1e-9),
    )
    if out_dir is not None:
        write_results(summary, out_dir)
    return summary
