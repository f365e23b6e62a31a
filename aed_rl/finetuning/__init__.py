"""Online fine-tuning of a trained checkpoint: interactive imitation (DAgger) with the scripted expert, and
its control, more demonstrations; from reward alone, a chunk critic choosing the best of N chunks, distilled
into the policy; rounds of gather, train, evaluate (``aed-rl finetune``)."""
from aed_rl.finetuning.config import (
    CriticConfig,
    FinetuneConfig,
    GateConfig,
    NoiseActorConfig,
    RolloutConfig,
    RoundEvalConfig,
    RoundTrainConfig,
)
from aed_rl.finetuning.extra_data import extra_buffer, extra_window_sampler, frozen_stages, mixed_buffer, window_rows
from aed_rl.finetuning.round_steps import FinetuneRefused
from aed_rl.finetuning.rounds import finetune

__all__ = [
    "CriticConfig",
    "FinetuneConfig",
    "FinetuneRefused",
    "GateConfig",
    "NoiseActorConfig",
    "RolloutConfig",
    "RoundEvalConfig",
    "RoundTrainConfig",
    "extra_buffer",
    "extra_window_sampler",
    "finetune",
    "frozen_stages",
    "mixed_buffer",
    "window_rows",
]
