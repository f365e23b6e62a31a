"""Offline training: typed configs, cached stages, the replay-buffer-fed loop (AED or a baseline), checkpoints, DDP,
policy loading."""
from aed_rl.trainers.checkpoint import CheckpointError, get_rng_state, load_checkpoint, save_checkpoint, set_rng_state
from aed_rl.trainers.configuration import (
    POLICY_KINDS,
    BaselineConfig,
    EvalConfig,
    FeatureConfig,
    OptimConfig,
    TokenizerConfig,
    TrainConfig,
    VAEConfig,
)
from aed_rl.trainers.overrides import load_config
from aed_rl.trainers.policy_kinds import PolicyKind, register_kind
from aed_rl.trainers.policy_loading import deployed_weights, load_policy
from aed_rl.trainers.schedule import make_optimizer, warmup_cosine_schedule
from aed_rl.trainers.stage_cache import StageCache, fingerprint
from aed_rl.trainers.stages import PreparedStages, prepare_stages
from aed_rl.trainers.trainer import CHECKPOINT_NAME, NonFiniteLoss, RunRefused, TrainResult, train, train_step
from aed_rl.trainers.training_buffer import make_history_dropout, make_training_buffer, make_window_sampler, state_normalizer

__all__ = [
    "CHECKPOINT_NAME",
    "POLICY_KINDS",
    "BaselineConfig",
    "CheckpointError",
    "EvalConfig",
    "FeatureConfig",
    "NonFiniteLoss",
    "RunRefused",
    "OptimConfig",
    "PolicyKind",
    "PreparedStages",
    "StageCache",
    "TokenizerConfig",
    "TrainConfig",
    "TrainResult",
    "VAEConfig",
    "deployed_weights",
    "fingerprint",
    "get_rng_state",
    "load_checkpoint",
    "load_config",
    "load_policy",
    "make_optimizer",
    "make_history_dropout",
    "make_training_buffer",
    "make_window_sampler",
    "state_normalizer",
    "prepare_stages",
    "register_kind",
    "save_checkpoint",
    "set_rng_state",
    "train",
    "train_step",
    "warmup_cosine_schedule",
]
