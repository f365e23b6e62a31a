"""Task names -> envs and scripted experts, across Meta-World and dm_control."""
from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase

from aed_rl.collectors.dm_control_env import DM_CONTROL_TASKS
from aed_rl.collectors.metaworld_env import METAWORLD_TASKS, MT10_TASKS

__all__ = ["TASK_GROUPS", "EXPERT_TASKS", "resolve_tasks", "make_env", "make_expert", "arm_mask"]

#: Shorthands accepted by :func:`resolve_tasks` (and ``aed-rl collect --tasks``).
TASK_GROUPS: dict[str, tuple[str, ...]] = {"mt10": MT10_TASKS, "mt50": METAWORLD_TASKS}
#: dm_control tasks with a scripted expert.
_DM_CONTROL_EXPERTS = ("reacher-easy", "reacher-hard", "point_mass-easy")
#: Every task with a scripted expert.
EXPERT_TASKS: tuple[str, ...] = METAWORLD_TASKS + _DM_CONTROL_EXPERTS


def _unknown(task: str) -> ValueError:
    return ValueError(
        f"unknown task {task!r}; valid tasks: Meta-World {list(METAWORLD_TASKS)}, "
        f"dm_control {list(DM_CONTROL_TASKS)}, or a group {sorted(TASK_GROUPS)}"
    )


def resolve_tasks(names: str | Sequence[str]) -> list[str]:
    """``"mt10"``, ``"reach-v3,push-v3"`` or a list -> task names (groups expanded, order kept).

    Examples:
        >>> resolve_tasks("reach-v3,point_mass-easy")
        ['reach-v3', 'point_mass-easy']
        >>> len(resolve_tasks("mt10"))
        10
    """
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    tasks: list[str] = []
    for name in names:
        for task in TASK_GROUPS.get(name, (name,)):
            if task not in METAWORLD_TASKS and task not in DM_CONTROL_TASKS:
                raise _unknown(task)
            if task not in tasks:
                tasks.append(task)
    if not tasks:
        raise ValueError("resolve_tasks: no task given")
    return tasks


def make_env(task: str, *, image_size: int = 64, max_steps: int | None = None,
             post_success_steps: int = 0, seed: int | None = None, task_set_seed: int = 0) -> EnvBase:
    """The TorchRL env of ``task`` (:class:`MetaWorldEnv` or :class:`DMControlTaskEnv`).

    ``max_steps=None`` keeps the env's default limit (Meta-World 500, dm_control 200).
    ``task_set_seed`` picks Meta-World's set of 50 task variations (collection
    uses 0; evaluate on unseen variations with another); dm_control ignores it.
    """
    kwargs = dict(image_size=image_size, post_success_steps=post_success_steps, seed=seed)
    if max_steps is not None:
        kwargs["max_steps"] = max_steps
    if task in METAWORLD_TASKS:
        from aed_rl.collectors.metaworld_env import MetaWorldEnv

        return MetaWorldEnv(task, task_set_seed=task_set_seed, **kwargs)
    if task in DM_CONTROL_TASKS:
        from aed_rl.collectors.dm_control_env import DMControlTaskEnv

        return DMControlTaskEnv(task, **kwargs)
    raise _unknown(task)


def make_expert(task: str) -> TensorDictModule:
    """The scripted expert of ``task`` (reads ``SIMULATOR_STATE_KEY``, writes ``ACTION_KEY``)."""
    from aed_rl.collectors import experts

    if task in METAWORLD_TASKS:
        return experts.MetaWorldExpert(task)
    if task.startswith("reacher-"):
        return experts.ReacherExpert()
    if task == "point_mass-easy":
        return experts.PointMassExpert()
    raise ValueError(f"make_expert: no scripted expert for {task!r}; tasks with one: {list(EXPERT_TASKS)}")


def arm_mask(task: str, action_dim: int) -> list[bool]:
    """Per action dimension: True for arm dims (summed over an interval, paper Eq. 2), False for a gripper.

    Meta-World: xyz hand deltas are arm dims, dim 3 is the gripper. dm_control
    tasks have no gripper: every dimension is treated as an arm dimension.
    """
    if task in METAWORLD_TASKS:
        return [True] * (action_dim - 1) + [False]
    if task in DM_CONTROL_TASKS:
        return [True] * action_dim
    raise _unknown(task)
