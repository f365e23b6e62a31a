"""Offline training: optimiser and schedule, checkpoints (the loop arrives with the training issue)."""
from aed_rl.trainers.checkpoint import CheckpointError, get_rng_state, load_checkpoint, save_checkpoint, set_rng_state
from aed_rl.trainers.schedule import make_optimizer, warmup_cosine_schedule

__all__ = [
    "CheckpointError",
    "get_rng_state",
    "load_checkpoint",
    "save_checkpoint",
    "set_rng_state",
    "make_optimizer",
    "warmup_cosine_schedule",
]
