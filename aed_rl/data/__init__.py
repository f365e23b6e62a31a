"""On-disk demonstration datasets, training windows, chunk transitions and normalisation statistics."""
from aed_rl.data.chunk_transitions import (
    REWARDS,
    ChunkTransitionSampler,
    check_absorbing_success,
    check_reward,
    chunk_transitions,
    success_reward,
    transition_buffer,
)
from aed_rl.data.dataset import DatasetWriter, DemonstrationDataset, step_schema
from aed_rl.data.history_dropout import HistoryDropout
from aed_rl.data.lerobot import from_lerobot, to_lerobot
from aed_rl.data.manifest import FORMAT_VERSION, MANIFEST_NAME, DatasetManifest
from aed_rl.data.normalization import DEFAULT_SCALE_FLOOR, MinMaxNormalizer
from aed_rl.data.synthetic import write_synthetic_dataset
from aed_rl.data.windows import WINDOW_SPANS, WindowFeature, WindowSampler, WindowTransform

__all__ = [
    "ChunkTransitionSampler",
    "DatasetManifest",
    "DatasetWriter",
    "DemonstrationDataset",
    "DEFAULT_SCALE_FLOOR",
    "FORMAT_VERSION",
    "HistoryDropout",
    "MANIFEST_NAME",
    "MinMaxNormalizer",
    "WINDOW_SPANS",
    "WindowFeature",
    "WindowSampler",
    "WindowTransform",
    "REWARDS",
    "check_absorbing_success",
    "check_reward",
    "chunk_transitions",
    "from_lerobot",
    "step_schema",
    "success_reward",
    "to_lerobot",
    "transition_buffer",
    "write_synthetic_dataset",
]
