"""A learner's rollouts labelled by the scripted expert: the data of interactive imitation (DAgger).

Each task's episodes run on a :class:`~aed_rl.collectors.BatchedEnv` whose slots are envs wrapped in an
:class:`~aed_rl.collectors.ExpertLabeller` (a label every ``n`` steps, where the learner replans), driven by
an :class:`~aed_rl.collectors.ExpertGate` around the learner: one policy call per step for all slots, and
every frame rendered (the rollouts become a dataset whose frames training reads). Episode ``e`` of task
``T`` starts from :func:`rollout_seed` ``(seed, T, e)``, so a round's episodes are reproducible and apart
from the evaluation's. Without labels (``labels=False``: fine-tuning from reward) the slots are the plain
envs, the policy acts alone, and each step keeps the env's reward instead (:data:`REWARD_ROLLOUT_KEYS`).
"""
from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import as_completed
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from aed_rl.collectors.batched_env import BatchedEnv, EpisodeStart, batched_rollouts, error_message
from aed_rl.collectors.expert_gate import ExpertGate
from aed_rl.collectors.expert_labels import ExpertLabeller
from aed_rl.collectors.registry import make_env, make_expert
from aed_rl.collectors.workers import worker_pool
from aed_rl.devices import resolve_device
from aed_rl.keys import (
    ACTION_KEY,
    DISAGREEMENT_KEY,
    EXPERT_ACTED_KEY,
    EXPERT_CHUNK_KEY,
    EXPERT_CHUNK_VALID_KEY,
    EXPERT_LABEL_SECONDS_KEY,
    EXPERT_LABEL_STEPS_KEY,
    IMAGE_KEY,
    LEARNER_ACTION_KEY,
    NEXT_SUCCESS_KEY,
    REWARD_KEY,
    STATE_KEY,
    SUCCESS_KEY,
)

__all__ = ["LabelledEpisode", "labelled_rollouts", "rollout_seed", "ROLLOUT_KEYS", "REWARD_ROLLOUT_KEYS"]

#: What is kept of each step of a labelled rollout.
ROLLOUT_KEYS = (IMAGE_KEY, STATE_KEY, ACTION_KEY, SUCCESS_KEY, EXPERT_CHUNK_KEY, EXPERT_CHUNK_VALID_KEY,
                EXPERT_ACTED_KEY, LEARNER_ACTION_KEY, DISAGREEMENT_KEY, EXPERT_LABEL_STEPS_KEY,
                EXPERT_LABEL_SECONDS_KEY, ("next", SUCCESS_KEY))
#: What is kept of each step of an unlabelled rollout (and ``REWARD_KEY`` ``[T]``, its ``("next", "reward")``).
REWARD_ROLLOUT_KEYS = (IMAGE_KEY, STATE_KEY, ACTION_KEY, SUCCESS_KEY, ("next", "reward"), NEXT_SUCCESS_KEY)


def rollout_seed(seed: int, task: str, episode: int) -> int:
    """Env and policy seed of a labelled rollout's episode (apart from :func:`~aed_rl.collectors.evaluation_seed`'s).

    Examples:
        >>> rollout_seed(0, "push-v3", 1) == rollout_seed(0, "push-v3", 1) != rollout_seed(1, "push-v3", 1)
        True
    """
    task_code = int.from_bytes(task.encode()[:8].ljust(8, b"\0"), "little") % 2**31
    return int(np.random.SeedSequence([0x1abe1, seed, task_code, episode]).generate_state(1)[0])


@dataclass
class LabelledEpisode:
    """One finished labelled rollout.

    Attributes:
        task: its task. episode: its index. seed: :func:`rollout_seed`.
        rollout: ``[T]`` with :data:`ROLLOUT_KEYS` (``None`` when it failed).
        error: ``"ExceptionType: message"`` when its env or the policy raised.
        seconds: its share of its job's wall time (the job's episodes share its batches).
    """

    task: str
    episode: int
    seed: int
    rollout: TensorDictBase | None = None
    error: str | None = None
    seconds: float = 0.0

    @property
    def success(self) -> bool:
        return self.rollout is not None and bool(self.rollout.get(("next", SUCCESS_KEY)).any())


@dataclass(frozen=True)
class _Job:
    task: str
    episodes: tuple[int, ...]
    seed: int
    image_size: int
    max_steps: int
    task_set_seed: int
    horizon: int
    gate: Mapping = field(default_factory=dict)
    labels: bool = True


def _labelled_env(job: _Job, every: int) -> EnvBase:
    return TransformedEnv(_plain_env(job), ExpertLabeller(make_expert(job.task), job.horizon, every))


def _plain_env(job: _Job) -> EnvBase:
    return make_env(job.task, image_size=job.image_size, max_steps=job.max_steps, task_set_seed=job.task_set_seed)


def _with_reward(rollout: TensorDictBase | None) -> TensorDictBase | None:
    if rollout is not None:
        rollout.set(REWARD_KEY, rollout.get(("next", "reward")).reshape(rollout.shape))
    return rollout


def _run_job(job: _Job, policy: nn.Module, envs: int) -> list[LabelledEpisode]:
    """The job's episodes on a :class:`BatchedEnv` of ``envs`` slots: labelled, the gate around ``policy``;
    else plain, ``policy`` alone."""
    policy.reset()
    every = policy.execute_steps
    if job.labels:
        actor, slot, kept = ExpertGate(policy, **job.gate), lambda: _labelled_env(job, every), ROLLOUT_KEYS
    else:
        actor, slot, kept = policy, lambda: _plain_env(job), REWARD_ROLLOUT_KEYS
    queue = [EpisodeStart(rollout_seed(job.seed, job.task, e), every_frame=True, key=e) for e in job.episodes]
    out = []
    try:
        env = TransformedEnv(BatchedEnv(slot, min(envs, len(queue)), queue, max_steps=job.max_steps), InitTracker())
    except Exception as err:  # noqa: BLE001 — no env, no episode: each fails with the reason
        return [LabelledEpisode(job.task, e.key, e.seed, error=error_message(err)) for e in queue]
    start = time.perf_counter()
    try:
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            for end in batched_rollouts(env, actor, lambda episode: kept):
                rollout = end.rollout if job.labels else _with_reward(end.rollout)
                out.append(LabelledEpisode(job.task, end.episode.key, end.episode.seed, rollout, end.error))
    finally:
        policy.chunk_gate = None
        env.close()
    for episode in out:
        episode.seconds = (time.perf_counter() - start) / len(out)
    return out


_worker: dict = {}


def _init_worker(policy: nn.Module, envs: int, device: torch.device | None) -> None:
    torch.set_num_threads(1)
    _worker.update(policy=policy if device is None else policy.to(device), envs=envs)


def _run_job_in_worker(job: _Job) -> list[LabelledEpisode]:
    return _run_job(job, _worker["policy"], _worker["envs"])


def labelled_rollouts(policy: nn.Module, tasks: Sequence[str], episodes: Mapping[str, Sequence[int]] | int, *,
                      seed: int, horizon: int, max_steps: int, image_size: int, task_set_seed: int = 0,
                      gate: Mapping | None = None, labels: bool = True, workers: int = 1, envs: int = 4,
                      device: str | torch.device | None = None) -> Iterator[LabelledEpisode]:
    """Every episode of every task, as each job (a task's episodes) ends.

    Args:
        policy: the learner, a :class:`~aed_rl.modules.ChunkPolicy` (it must pickle for ``workers > 1``).
        tasks: the tasks. episodes: per task the episode indices to run (an int ``E``: ``0 .. E-1`` of each).

    Keyword Args:
        seed: the round's seed (:func:`rollout_seed`). horizon: ``H`` of the expert labels.
        max_steps: the step limit. image_size: the frames' side (the policy's).
        task_set_seed: Meta-World's variation set (0: the demonstrations').
        gate: :class:`~aed_rl.collectors.ExpertGate` keyword arguments (``mode``, ``beta``, ...).
        labels: label the rollouts with the expert (:data:`ROLLOUT_KEYS`); False: the policy alone, each
            step's reward kept (:data:`REWARD_ROLLOUT_KEYS`; ``horizon`` and ``gate`` unused).
        workers: processes of one torch thread each. envs: slots per process.
        device: where the policy runs (moved there in this process or in each worker; send it on the CPU);
            ``None``: where it is.
    """
    device = None if device is None else resolve_device(device)
    if isinstance(episodes, int):
        episodes = {task: range(episodes) for task in tasks}
    jobs = [_Job(task, tuple(episodes[task]), seed, image_size, max_steps, task_set_seed, horizon, dict(gate or {}),
                 labels) for task in tasks if len(episodes[task])]
    if workers == 1 or len(jobs) <= 1:
        policy = policy if device is None else policy.to(device)
        for job in jobs:
            yield from _run_job(job, policy, envs)
        return
    with worker_pool(min(workers, len(jobs)), "labelled rollouts", _init_worker, (policy, envs, device)) as pool:
        for future in as_completed([pool.submit(_run_job_in_worker, job) for job in jobs]):
            yield from future.result()
