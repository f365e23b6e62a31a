"""Envs, scripted experts, demonstration collection, evaluation rollouts and the expert-labelled rollouts of
interactive imitation.

Names are imported lazily: importing ``aed_rl.collectors.rendering`` must not
import MuJoCo (TorchRL's envs do), so that ``select_mujoco_gl`` can still
choose the OpenGL backend.
"""
from importlib import import_module

_EXPORTS = {
    "BatchedEnv": "batched_env",
    "batched_rollouts": "batched_env",
    "EpisodeStart": "batched_env",
    "RenderEveryFrame": "frame_requests",
    "CameraRig": "cameras",
    "CollectionReport": "collection",
    "collect_demonstrations": "collection",
    "DMControlTaskEnv": "dm_control_env",
    "EpisodeLog": "episode_log",
    "EPISODE_LOG_NAME": "episode_log",
    "EpisodeRecord": "evaluation",
    "EVAL_TASK_SET_SEED": "evaluation",
    "evaluate": "evaluation",
    "evaluation_seed": "evaluation",
    "expert_chunk": "expert_labels",
    "ExpertLabeller": "expert_labels",
    "ExpertGate": "expert_gate",
    "GATE_MODES": "expert_gate",
    "LabelledEpisode": "labelled_rollouts",
    "labelled_rollouts": "labelled_rollouts",
    "video_format": "video",
    "write_video": "video",
    "DM_CONTROL_TASKS": "dm_control_env",
    "DM_CONTROL_INSTRUCTIONS": "instructions",
    "METAWORLD_INSTRUCTIONS": "instructions",
    "MetaWorldEnv": "metaworld_env",
    "METAWORLD_CAMERAS": "metaworld_env",
    "METAWORLD_TASKS": "metaworld_env",
    "MT10_TASKS": "metaworld_env",
    "MetaWorldExpert": "experts",
    "PointMassExpert": "experts",
    "ReacherExpert": "experts",
    "EXPERT_TASKS": "registry",
    "TASK_GROUPS": "registry",
    "arm_mask": "registry",
    "make_env": "registry",
    "make_expert": "registry",
    "resolve_tasks": "registry",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'aed_rl.collectors' has no attribute {name!r}")
    return getattr(import_module(f"aed_rl.collectors.{_EXPORTS[name]}"), name)


def __dir__():
    return __all__
