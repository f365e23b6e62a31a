"""``BatchedEnv``: N copies of one env stepped in lockstep, each slot starting the next episode of a queue.

A TorchRL :class:`~torchrl.envs.EnvBase` of batch size ``[N]`` over N
unbatched envs of one task: one ``step`` steps every slot, and a partial
reset (``"_reset"`` ``[N, 1]``, as :meth:`~torchrl.envs.EnvBase.step_and_maybe_reset`
and TorchRL's collectors send it) resets only the slots that finished. Each
reset slot takes the next :class:`EpisodeStart` of the queue and seeds its
env with that episode's own seed, so N slots run exactly the episodes (and
seeds) that one env would run one after the other. Put an ``InitTracker``
on it (``TransformedEnv(BatchedEnv(...), InitTracker())``) so a policy sees
each slot's episode start in its row of ``is_init``.

Why not ``SerialEnv``: its sub-envs are seeded ``seed, seed + 1, ...`` at
once (``set_seed``), with no per-slot seed at a partial reset, and a sub-env
that raises fails the whole batch. Here:

- a slot whose env raises (or whose action is NaN/infinite) ends its own
  episode with the reason in :attr:`BatchedEnv.errors`, its env is rebuilt,
  and the other slots go on; a reset that raises is logged in
  :attr:`BatchedEnv.reset_failures` and the slot takes the next episode;
- a slot whose queue is empty goes idle: it is not stepped again, reports
  ``done=False`` and its last observation, its frame marked rendered (so it
  is never reset and costs a policy row, not a simulator step, and a policy
  that reads frames on request does not refuse it);
- an episode flagged ``every_frame`` gets its action without
  :data:`~aed_rl.keys.FRAME_REQUEST_KEY`, so an env that honours frame
  requests renders every frame of it (videos).

Without a queue (``episodes=None``) slots reset forever with their env's own
RNG, e.g. under a ``Collector``.

Examples:
    >>> from torchrl.envs import InitTracker, TransformedEnv
    >>> from aed_rl.collectors import make_env
    >>> queue = [EpisodeStart(seed) for seed in (3, 4, 5)]
    >>> env = TransformedEnv(BatchedEnv(lambda: make_env("point_mass-easy", image_size=16), 2, queue,
    ...                                 max_steps=3), InitTracker())
    >>> td = env.reset()
    >>> td.batch_size, env.base_env.slot_episodes == queue[:2]
    (torch.Size([2]), True)
    >>> env.close()
"""
from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import LazyStackedTensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, TransformedEnv

from aed_rl.keys import ACTION_KEY, FRAME_RENDERED_KEY, FRAME_REQUEST_KEY

__all__ = ["BatchedEnv", "EpisodeStart", "EpisodeEnd", "batched_rollouts", "error_message"]


@dataclass(frozen=True)
class EpisodeStart:
    """One episode of a :class:`BatchedEnv`'s queue.

    Attributes:
        seed: the env seed it starts with (``env.set_seed(seed)`` before its reset).
        every_frame: render every frame of it (its actions go without ``FRAME_REQUEST_KEY``).
        key: the caller's name for it (e.g. ``(task, episode)``).
    """

    seed: int
    every_frame: bool = False
    key: object = None


def error_message(err: BaseException) -> str:
    """``"ExceptionType: first line of the message"``."""
    message = str(err).strip().splitlines()
    return f"{type(err).__name__}: {message[0] if message else ''}".strip()


class BatchedEnv(EnvBase):
    """``num_envs`` envs built by ``make`` (unbatched, identical specs) as one env of batch size ``[num_envs]``.

    Args:
        make: builds one env: slot 0's at construction, the others' at their first reset, and again after a
            slot's env raised (a build that raises at a reset fails that episode).
        num_envs: slots N.
        episodes: the queue of episodes; ``None`` resets slots without reseeding, forever.
        max_steps: truncate a slot's episode after this many steps (``None``: the env's own limit only).

    Attributes:
        slot_episodes: the :class:`EpisodeStart` each slot runs (``None``: idle, or no queue).
        slot_steps: ``long [N]``, steps of each slot's current episode.
        errors: per slot, the error that ended its episode at the last step (``None``: none).
        reset_failures: ``(EpisodeStart, error)`` of episodes whose reset raised (the caller drains it).
    """

    def __init__(self, make: Callable[[], EnvBase], num_envs: int, episodes: Iterable[EpisodeStart] | None = None,
                 *, max_steps: int | None = None) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"BatchedEnv: num_envs must be an int >= 1, got {num_envs!r}")
        self._make = make
        # the other slots' envs are built at their first reset, where a failure ends the episode it was for
        self.envs: list[EnvBase | None] = [make()] + [None] * (num_envs - 1)
        first = self.envs[0]
        if first.batch_size != torch.Size([]):
            raise ValueError(f"BatchedEnv: make must build unbatched envs, got batch_size {list(first.batch_size)}")
        super().__init__(batch_size=torch.Size([num_envs]), device=first.device)
        self.observation_spec = first.observation_spec.expand(num_envs).clone()
        self.action_spec = first.action_spec.expand(num_envs, *first.action_spec.shape).clone()
        self.reward_spec = first.reward_spec.expand(num_envs, *first.reward_spec.shape).clone()
        self.done_spec = first.full_done_spec.expand(num_envs).clone()
        self._queue = None if episodes is None else deque(episodes)
        self.max_steps = max_steps
        self.slot_episodes: list[EpisodeStart | None] = [None] * num_envs
        self.slot_steps = torch.zeros(num_envs, dtype=torch.long)
        self.errors: list[str | None] = [None] * num_envs
        self.reset_failures: list[tuple[EpisodeStart, str]] = []
        self._idle = [False] * num_envs
        #: each slot's last observation (before its first reset: the spec's zeros)
        self._last: list[TensorDictBase] = [first.observation_spec.zero() for _ in range(num_envs)]

    def _rebuild(self, slot: int) -> None:
        """Drop ``slot``'s env (it raised); its next reset builds a new one."""
        try:
            self.envs[slot].close()
        except Exception:  # noqa: BLE001 — an env that just raised may not close cleanly either
            pass
        self.envs[slot] = None

    def _done_flags(self, done: bool) -> dict[str, torch.Tensor]:
        flag = torch.tensor([done])
        return {"done": flag, "terminated": flag.clone(), "truncated": torch.zeros(1, dtype=torch.bool)}

    def _start(self, slot: int) -> TensorDictBase:
        """Reset ``slot`` into the next episode that resets cleanly (or make it idle)."""
        while True:
            episode = None
            if self._queue is not None:
                if not self._queue:
                    self._idle[slot], self.slot_episodes[slot] = True, None
                    return self._frozen(slot, done=False)
                episode = self._queue.popleft()
            try:
                if self.envs[slot] is None:
                    self.envs[slot] = self._make()
                env = self.envs[slot]
                if episode is not None:
                    env.set_seed(episode.seed)
                out = env.reset()
            except Exception as err:  # noqa: BLE001 — the episode fails, the slot goes on
                if self.envs[slot] is not None:
                    self._rebuild(slot)
                if episode is None:
                    raise
                self.reset_failures.append((episode, error_message(err)))
                continue
            self.slot_episodes[slot], self.slot_steps[slot] = episode, 0
            self._last[slot] = out.exclude(*self.done_keys)
            return out

    def _frozen(self, slot: int, done: bool) -> TensorDictBase:
        """The slot's last observation with done flags ``done`` (an idle slot's frame marked rendered)."""
        out = self._last[slot].clone()
        out.update(self._done_flags(done))
        if self._idle[slot] and FRAME_RENDERED_KEY in out.keys(True):
            # an idle slot runs no episode and nothing of it is kept: a policy that reads its frame
            # (e.g. at the is_init of its last reset) must not find it unrendered
            out.set(FRAME_RENDERED_KEY, torch.ones_like(out.get(FRAME_RENDERED_KEY)))
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        mask = [True] * self.batch_size[0] if reset is None else reset.reshape(self.batch_size[0], -1).any(-1).tolist()
        outs = []
        for slot, again in enumerate(mask):
            if again and not self._idle[slot]:
                outs.append(self._start(slot))
            else:
                outs.append(self._frozen(slot, done=False))
        return LazyStackedTensorDict.lazy_stack(outs).to_tensordict()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        outs = []
        for slot, env in enumerate(self.envs):
            self.errors[slot] = None
            if self._idle[slot]:
                out = self._frozen(slot, done=False)
                out.set("reward", torch.zeros(self.reward_spec.shape[1:]))
                outs.append(out)
                continue
            action = tensordict[slot]
            episode = self.slot_episodes[slot]
            if episode is not None and episode.every_frame:
                action = action.exclude(FRAME_REQUEST_KEY)
            try:
                value = action.get(ACTION_KEY)
                if not torch.isfinite(value).all():
                    raise ValueError(f"the policy returned a non-finite action {value.tolist()}")
                out = env.step(action.select(ACTION_KEY, FRAME_REQUEST_KEY, strict=False)).get("next")
            except Exception as err:  # noqa: BLE001 — any failure of a slot's step ends its episode
                self.errors[slot] = error_message(err)
                self._rebuild(slot)
                out = self._frozen(slot, done=True)
                out.set("reward", torch.zeros(self.reward_spec.shape[1:]))
                outs.append(out)
                continue
            self.slot_steps[slot] += 1
            if self.max_steps is not None and self.slot_steps[slot] >= self.max_steps:
                out.set("truncated", torch.ones_like(out.get("truncated")))
                out.set("done", torch.ones_like(out.get("done")))
            self._last[slot] = out.exclude("reward", *self.done_keys)
            outs.append(out)
        return LazyStackedTensorDict.lazy_stack(outs).to_tensordict()

    def _set_seed(self, seed: int | None) -> None:
        """Seed slot ``i``'s env with ``seed + i`` (queued episodes bring their own seeds)."""
        for slot, env in enumerate(self.envs):
            if env is not None:
                env.set_seed(None if seed is None else seed + slot)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.envs:
            try:
                if env is not None:
                    env.close()
            except Exception:  # noqa: BLE001 — close every slot
                pass
        super().close(raise_if_closed=raise_if_closed)


@dataclass
class EpisodeEnd:
    """One finished episode of :func:`batched_rollouts`.

    Attributes:
        episode: its :class:`EpisodeStart`.
        rollout: ``[T]``, the keys asked for of each of its steps (``None`` when it failed).
        error: ``"ExceptionType: message"`` when its env or the policy raised.
    """

    episode: EpisodeStart
    rollout: TensorDictBase | None = None
    error: str | None = None


def step_seed(seeds: Sequence[int]) -> int:
    """Torch seed of a batch's policy noise from the episode seeds its slots run (one slot: that seed itself).

    Examples:
        >>> step_seed([7]), step_seed([7, 8]) == step_seed([7, 8]) != step_seed([8, 7])
        (7, True)
    """
    if len(seeds) == 1:
        return int(seeds[0])
    return int(np.random.SeedSequence([int(s) for s in seeds]).generate_state(1)[0])


def batched_rollouts(env: TransformedEnv, policy: Callable[[TensorDictBase], TensorDictBase],
                     keys: Callable[[EpisodeStart], Sequence[NestedKey]]) -> Iterator[EpisodeEnd]:
    """Every episode of ``env``'s queue (a ``TransformedEnv`` of a :class:`BatchedEnv` with an
    ``InitTracker``), one policy call per step for all slots, as each episode ends.

    The torch RNG is reseeded with :func:`step_seed` of the running episodes' seeds whenever a slot starts
    one, so the policy's noise depends on the episodes and the batch size only (one slot: each episode
    seeded with its own seed, as a sequential rollout seeds it). Run it inside
    ``torch.random.fork_rng`` to keep the caller's RNG. A policy that raises fails every running episode
    (all slots restart); an env that raises fails its slot's episode only.

    Args:
        keys: the keys (e.g. ``("next", SUCCESS_KEY)``) to keep of each step of an episode.
    """
    base: BatchedEnv = env.base_env
    slots = base.batch_size[0]
    steps: list[list[TensorDictBase]] = [[] for _ in range(slots)]
    td = env.reset()
    while True:
        yield from (EpisodeEnd(e, error=error) for e, error in base.reset_failures)
        base.reset_failures.clear()
        running = [e for e in base.slot_episodes if e is not None]
        if not running:
            return
        if td.get("is_init").any():
            torch.manual_seed(step_seed([e.seed for e in running]))
        episodes = list(base.slot_episodes)
        try:
            td = policy(td)
        except Exception as err:  # noqa: BLE001 — the policy failed every running episode
            yield from (EpisodeEnd(e, error=error_message(err)) for e in running)
            steps = [[] for _ in range(slots)]
            td = env.reset()
            continue
        td, td_next = env.step_and_maybe_reset(td)
        done = td.get(("next", "done")).reshape(slots)
        for slot, episode in enumerate(episodes):
            if episode is None:
                continue
            if base.errors[slot] is not None:
                steps[slot] = []
                yield EpisodeEnd(episode, error=base.errors[slot])
                continue
            steps[slot].append(td[slot].select(*keys(episode)))
            if done[slot]:
                rollout, steps[slot] = torch.stack(steps[slot]), []
                yield EpisodeEnd(episode, rollout)
        td = td_next
