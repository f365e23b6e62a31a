"""Envs, scripted experts, demonstration collection and evaluation rollouts."""
from aed_rl.collectors.cameras import CameraRig
from aed_rl.collectors.collection import CollectionReport, collect_demonstrations
from aed_rl.collectors.dm_control_env import DM_CONTROL_TASKS, DMControlTaskEnv
from aed_rl.collectors.experts import MetaWorldExpert, PointMassExpert, ReacherExpert
from aed_rl.collectors.instructions import DM_CONTROL_INSTRUCTIONS, METAWORLD_INSTRUCTIONS
from aed_rl.collectors.metaworld_env import METAWORLD_CAMERAS, METAWORLD_TASKS, MT10_TASKS, MetaWorldEnv
from aed_rl.collectors.registry import EXPERT_TASKS, TASK_GROUPS, arm_mask, make_env, make_expert, resolve_tasks

__all__ = [
    "CameraRig",
    "CollectionReport",
    "collect_demonstrations",
    "DMControlTaskEnv",
    "DM_CONTROL_TASKS",
    "DM_CONTROL_INSTRUCTIONS",
    "EXPERT_TASKS",
    "MetaWorldEnv",
    "MetaWorldExpert",
    "METAWORLD_CAMERAS",
    "METAWORLD_INSTRUCTIONS",
    "METAWORLD_TASKS",
    "MT10_TASKS",
    "PointMassExpert",
    "ReacherExpert",
    "TASK_GROUPS",
    "arm_mask",
    "make_env",
    "make_expert",
    "resolve_tasks",
]
