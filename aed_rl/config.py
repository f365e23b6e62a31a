"""Typed, validated size presets for the AED world action model.

Three presets:

- ``tiny``: unit tests, seconds on a CPU;
- ``cpu``: the default job, minutes on 2 cores;
- ``paper``: the paper's sizes (App. C.1), for a GPU; building it on the
  ``meta`` device is the CPU-side check.

Modules take plain keyword arguments; only ``make_*`` factories read a config.
Data-dependent sizes (action/state dims, the fitted tokenizer's vocabulary)
come from the dataset and tokenizer, never from here.

Examples:
    >>> from aed_rl.config import get_preset
    >>> cfg = get_preset("tiny")
    >>> cfg.interval  # k = H_h / V
    2
    >>> get_preset("tiny", aed_heads=3)
    Traceback (most recent call last):
        ...
    ValueError: ModelConfig: model_dim=32 must be divisible by aed_heads=3 (each AED head is d_a / psi wide)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["ModelConfig", "PRESETS", "RENAMED_FIELDS", "get_preset"]

#: Old name -> new name of :class:`ModelConfig` fields. ``action_dim`` was the width ``d_a``, while every
#: module's ``action_dim`` is the action size ``d_f``: saved configs of the old name are converted
#: (:meth:`ModelConfig.from_dict`), overrides of it refused with the new name.
RENAMED_FIELDS = {"action_dim": "model_dim"}


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of every AED-WAM component.

    Attributes:
        model_dim: width ``d_a`` of the action expert and the dictionary (not the action size
            ``d_f``, which the dataset gives; checkpoints from before the rename call it ``action_dim``).
        video_dim: width ``d_v`` of the video expert.
        layers: transformer layers per expert.
        heads: heads of the experts' joint attention (both experts use the
            same heads and ``head_dim`` so one attention spans both).
        head_dim: width of one joint-attention head; each expert projects its
            own width to ``heads * head_dim`` (the paper's 1024-wide action
            expert attends with the 5B video expert's 24 x 128 heads).
        aed_heads: heads ``psi`` of the AED attention blocks (visual memory,
            dictionary encoder, transition predictor); divides ``model_dim``.
        dictionary_size: requested number of valid dictionary entries ``N``
            (the FAST vocabulary size to fit; the fitted tokenizer's
            ``vocab_size`` is what the dictionary finally uses).
        memory_queries: learnable visual-memory queries ``L``.
        memory_blocks: visual-memory compressor blocks (paper: 2).
        encoder_blocks: dictionary-encoder blocks (paper: 1).
        transition_blocks: transition-predictor blocks (paper: 3).
        intervals: history intervals / future frames ``V``.
        history: past actions ``H_h`` aggregated into ``V`` intervals.
        horizon: predicted action chunk length ``H``.
        max_tokens: FAST tokens kept per interval ``M``.
        image_size: side of each square camera view, in pixels.
        mlp_ratio: FFN hidden width as a multiple of the block width.
        execute_steps: actions executed before replanning.
        euler_steps: Euler steps ``K`` of the flow-matching sampler.
        tau_shift: shift ``s`` of the shifted-uniform flow-time schedule.
    """

    model_dim: int
    video_dim: int
    layers: int
    heads: int
    head_dim: int
    aed_heads: int
    dictionary_size: int
    memory_queries: int
    memory_blocks: int = 2
    encoder_blocks: int = 1
    transition_blocks: int = 3
    intervals: int = 8
    history: int = 32
    horizon: int = 32
    max_tokens: int = 32
    image_size: int = 64
    mlp_ratio: float = 4.0
    execute_steps: int = 10
    euler_steps: int = 10
    tau_shift: float = 5.0

    def __post_init__(self) -> None:
        positive = (
            "model_dim video_dim layers heads head_dim aed_heads dictionary_size memory_queries "
            "memory_blocks encoder_blocks transition_blocks intervals history "
            "horizon max_tokens image_size execute_steps euler_steps"
        ).split()
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ModelConfig: {name} must be a positive int, got {value!r}")
        if self.model_dim % self.aed_heads:
            raise ValueError(
                f"ModelConfig: model_dim={self.model_dim} must be divisible by "
                f"aed_heads={self.aed_heads} (each AED head is d_a / psi wide)"
            )
        if self.history % self.intervals:
            raise ValueError(
                f"ModelConfig: history={self.history} must be divisible by intervals={self.intervals} "
                "(k = H_h / V actions per interval)"
            )
        if self.execute_steps > self.horizon:
            raise ValueError(
                f"ModelConfig: execute_steps={self.execute_steps} exceeds horizon={self.horizon}"
            )
        if self.mlp_ratio <= 0 or self.tau_shift <= 0:
            raise ValueError("ModelConfig: mlp_ratio and tau_shift must be > 0")

    @property
    def interval(self) -> int:
        """``k = H_h / V``: past actions per history interval."""
        return self.history // self.intervals

    def replace(self, **changes) -> "ModelConfig":
        """A validated copy with some fields changed (a renamed or unknown field is refused, naming it)."""
        _refuse_unknown(changes)
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, values: dict) -> "ModelConfig":
        """The config of a saved ``dataclasses.asdict`` dict; old field names (:data:`RENAMED_FIELDS`,
        as checkpoints written before the rename spell them) are converted."""
        values = {RENAMED_FIELDS.get(name, name): value for name, value in values.items()}
        _refuse_unknown(values)
        return cls(**values)


def _refuse_unknown(names) -> None:
    for name in names:
        if name in RENAMED_FIELDS:
            raise ValueError(f"ModelConfig: {name!r} is now {RENAMED_FIELDS[name]!r} (the expert width d_a; the "
                             f"action size d_f comes from the dataset): rename the key")
    unknown = sorted(set(names) - {f.name for f in dataclasses.fields(ModelConfig)})
    if unknown:
        raise ValueError(f"ModelConfig: unknown field(s) {unknown}")


PRESETS: dict[str, ModelConfig] = {
    "tiny": ModelConfig(
        model_dim=32, video_dim=32, layers=2, heads=2, head_dim=16, aed_heads=2,
        dictionary_size=64,
        memory_queries=4, memory_blocks=1, transition_blocks=1, intervals=4,
        history=8, horizon=8, max_tokens=8, image_size=16, execute_steps=4,
        euler_steps=4,
    ),
    "cpu": ModelConfig(
        model_dim=128, video_dim=192, layers=4, heads=4, head_dim=32, aed_heads=4,
        dictionary_size=512,
        memory_queries=32, intervals=8, history=32, horizon=32, max_tokens=32,
        image_size=64,
    ),
    "paper": ModelConfig(
        model_dim=1024, video_dim=3072, layers=30, heads=24, head_dim=128,
        aed_heads=8, dictionary_size=2048,
        memory_queries=128, intervals=8, history=32, horizon=32, max_tokens=32,
        image_size=224,
    ),
}


def get_preset(name: str, **overrides) -> ModelConfig:
    """The preset ``name`` (``tiny``, ``cpu`` or ``paper``), with overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides) if overrides else PRESETS[name]
