"""Where a policy's Meta-World episodes end: hand and object against the goal.

A success rate says how often a policy fails; this says where the failures go. Each episode is
rolled out as :func:`~aed_rl.collectors.evaluate` runs it (same envs, same seeds: the same
episodes as an evaluation with the same ``seed``), and the simulator state's hand, object and goal
positions (Meta-World observation ``[0:3]``, ``[4:7]`` and ``[36:39]``, in metres) are summarised:
how close the hand and the object came to the goal, and where they were at the end. A policy that
gets near the goal and then leaves has a small ``hand_goal_min`` and a large ``hand_goal_final``;
:func:`plot_end_states` draws the final hand positions seen from above.
"""
from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase

from aed_rl.analysis.plotting import save_figure, subplots
from aed_rl.keys import SIMULATOR_STATE_KEY, SUCCESS_KEY

__all__ = ["EndState", "end_state", "end_states", "end_state_table", "plot_end_states"]

_HAND, _OBJECT, _GOAL = slice(0, 3), slice(4, 7), slice(36, 39)
_OBS_DIM = 39


@dataclass(frozen=True)
class EndState:
    """One episode's approach to the goal (distances in metres).

    ``hand_goal_*`` is the success criterion of ``reach``; ``object_goal_*`` that of the tasks that
    move an object to a goal (``push``, ``pick-place``, ``peg-insert-side``).
    """

    task: str
    episode: int
    success: bool
    length: int
    hand_goal_min: float
    hand_goal_final: float
    object_goal_min: float
    object_goal_final: float
    final_hand: tuple[float, float, float]
    goal: tuple[float, float, float]


def end_state(rollout: TensorDictBase, task: str, episode: int) -> EndState:
    """The :class:`EndState` of one rollout ``[T]`` whose ``("next", SIMULATOR_STATE_KEY)`` is ``[T, 39]``."""
    obs = rollout.get(("next", SIMULATOR_STATE_KEY), None)
    if obs is None or obs.ndim != 2 or obs.shape[-1] != _OBS_DIM:
        shape = None if obs is None else tuple(obs.shape)
        raise ValueError(f"end_state: {task!r} needs ('next', {SIMULATOR_STATE_KEY!r}) of shape [T, {_OBS_DIM}] "
                         f"(a Meta-World observation), got {shape}")
    obs = obs.as_subclass(torch.Tensor).double()
    goal = obs[:, _GOAL]
    hand_goal = (obs[:, _HAND] - goal).norm(dim=-1)
    object_goal = (obs[:, _OBJECT] - goal).norm(dim=-1)
    return EndState(task, episode, bool(rollout.get(("next", SUCCESS_KEY)).any()), rollout.shape[0],
                    float(hand_goal.min()), float(hand_goal[-1]), float(object_goal.min()), float(object_goal[-1]),
                    tuple(obs[-1, _HAND].tolist()), tuple(goal[-1].tolist()))


def end_states(policy: Callable[[TensorDictBase], TensorDictBase], tasks: Sequence[str], episodes_per_task: int,
               *, seed: int = 0, max_steps: int | None = None, envs: int | None = None, progress: bool = True,
               **env_kwargs) -> list[EndState]:
    """Rolls ``policy`` out on each Meta-World task's evaluation episodes and returns their end states.

    Args:
        policy: a TorchRL policy, as for :func:`~aed_rl.collectors.evaluate`.
        tasks: Meta-World task names.
        episodes_per_task: episodes ``0 .. n-1`` of each task.

    Keyword Args:
        seed: evaluation seed (the same episodes as ``evaluate(..., seed=seed)``).
        max_steps: step limit per episode (``None``: the env's).
        envs: envs stepped in lockstep, one policy call per step: the episodes of
            ``evaluate(..., envs=envs)`` (``None``: evaluate's default; 1: the sequential ones).
        progress: a tqdm bar over the episodes.
        env_kwargs: more arguments of :func:`~aed_rl.collectors.make_env` (``image_size``, ``task_set_seed``).
    """
    from tqdm.auto import tqdm

    from torchrl.envs import InitTracker, TransformedEnv

    from aed_rl.collectors import make_env
    from aed_rl.collectors.batched_env import BatchedEnv, EpisodeStart, batched_rollouts
    from aed_rl.collectors.evaluation import DEFAULT_ENVS, EVAL_TASK_SET_SEED, evaluation_seed
    from aed_rl.collectors.instructions import METAWORLD_INSTRUCTIONS

    unknown = [t for t in tasks if t not in METAWORLD_INSTRUCTIONS]
    if unknown:
        raise ValueError(f"end_states: {unknown} are not Meta-World tasks (hand, object and goal positions "
                         "are read from the Meta-World observation)")
    states = []
    bar = tqdm(total=len(tasks) * episodes_per_task, desc="end states", disable=not progress)
    envs = DEFAULT_ENVS if envs is None else envs
    env_kwargs = {"task_set_seed": EVAL_TASK_SET_SEED} | env_kwargs
    keys = [("next", SIMULATOR_STATE_KEY), ("next", SUCCESS_KEY)]
    for task in tasks:
        queue = [EpisodeStart(evaluation_seed(seed, task, e), key=e) for e in range(episodes_per_task)]
        env = TransformedEnv(BatchedEnv(lambda: make_env(task, max_steps=max_steps, **env_kwargs),
                                        min(envs, episodes_per_task), queue, max_steps=max_steps), InitTracker())
        try:
            with torch.random.fork_rng(devices=[]), torch.no_grad():
                for end in batched_rollouts(env, policy, lambda episode: keys):
                    if end.error is not None:
                        raise RuntimeError(f"end_states: {task} episode {end.episode.key} failed: {end.error}")
                    states.append(end_state(end.rollout, task, end.episode.key))
                    bar.update()
        finally:
            env.close()
    bar.close()
    states.sort(key=lambda s: (tasks.index(s.task), s.episode))
    return states


def end_state_table(states: Sequence[EndState]) -> str:
    """Markdown: per task, successes and the median distances to the goal of the failed episodes (cm)."""
    lines = ["| task | success | failed: hand–goal closest | at the end | object–goal closest | at the end |",
             "|---|---|---|---|---|---|"]
    for task in dict.fromkeys(s.task for s in states):
        mine = [s for s in states if s.task == task]
        failed = [s for s in mine if not s.success]

        def cm(field: str) -> str:
            return f"{100 * statistics.median(getattr(s, field) for s in failed):.1f}" if failed else "–"

        lines.append(f"| {task} | {sum(s.success for s in mine)}/{len(mine)} | {cm('hand_goal_min')} | "
                     f"{cm('hand_goal_final')} | {cm('object_goal_min')} | {cm('object_goal_final')} |")
    return "\n".join(lines)


def plot_end_states(states: Sequence[EndState], path: str | Path, *, title: str = "") -> Path:
    """Top view (x, y) of each episode's final hand position (o: success, x: failure) and goal (·), per task."""
    tasks = list(dict.fromkeys(s.task for s in states))
    fig, ax = subplots(figsize=(6, 5))
    for i, task in enumerate(tasks):
        color = f"C{i % 10}"
        mine = [s for s in states if s.task == task]
        for success, marker in ((True, "o"), (False, "x")):
            pts = [s.final_hand for s in mine if s.success == success]
            if pts:
                ax.scatter([p[0] for p in pts], [p[1] for p in pts], marker=marker, color=color, s=30,
                           label=f"{task} ({'success' if success else 'failure'})")
        ax.scatter([s.goal[0] for s in mine], [s.goal[1] for s in mine], marker=".", color=color, s=12, alpha=0.6)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "final hand positions (·: goals)")
    ax.legend(fontsize=7, loc="best")
    ax.set_aspect("equal", adjustable="datalim")
    return save_figure(fig, path, dpi=120)
