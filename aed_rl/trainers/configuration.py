"""Typed, validated configuration of a training run (one TOML file per run; shipped ones in ``aed_rl/configs/``).

A run is: fit the FAST tokenizer -> train and freeze the video VAE ->
precompute frozen features -> train the world action model. Each stage has
its own section; ``load_config(TrainConfig, "path/to/x.toml", ["optim.lr=3e-4"])``
builds one (see :mod:`aed_rl.trainers.overrides`).

Examples:
    >>> cfg = TrainConfig(dataset="data/ds", run_dir="runs/x", preset="tiny", model={"layers": 1})
    >>> cfg.model_config().layers, cfg.model_switches(), cfg.aggregation_mode().value
    (1, {'prefix': 'aed'}, 'agg_tok')
    >>> act = TrainConfig(preset="tiny", policy="act")
    >>> act.kind().name, dict(act.switches()), act.policy_settings().latent_dim
    ('act', {}, 32)
    >>> TokenizerConfig(aggregation="mlp")
    Traceback (most recent call last):
        ...
    ValueError: TokenizerConfig: aggregation='mlp'; expected one of ('agg_tok', 'tok_agg') (the MLP encoding is model.action_encoding='mlp')
    >>> TrainConfig(preset="tiny", model={"depth": 3})
    Traceback (most recent call last):
        ...
    ValueError: TrainConfig.model: unknown key(s) ['depth']; valid: ModelConfig fields and ['action_encoding', 'injection', 'memory_source', 'prefix', 'state_conditioning', 'transition_inputs']
    >>> TrainConfig(policy="bc")
    Traceback (most recent call last):
        ...
    ValueError: TrainConfig: policy='bc'; expected one of ('aed', 'flow_matching', 'act', 'diffusion')
    >>> TrainConfig(preset="tiny", model={"injection": "film"})
    Traceback (most recent call last):
        ...
    ValueError: TrainConfig.model: injection='film'; expected one of ('prefix', 'cross_attention')
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from aed_rl.collectors.evaluation import DEFAULT_ENVS, EVAL_TASK_SET_SEED
from aed_rl.config import RENAMED_FIELDS, ModelConfig, get_preset
from aed_rl.devices import check_device_name
from aed_rl.modules import ActionTransformer, AggregationMode
from aed_rl.objectives import ABLATIONS, LossConfig, ablation_loss_config
from aed_rl.trainers.checks import fraction, non_negative, positive
from aed_rl.trainers.policy_kinds import KINDS, POLICY_KINDS, PolicyKind, Switches, switch_names
from aed_rl.trainers.run_logging import LOGGERS

__all__ = ["TrainConfig", "EvalConfig", "OptimConfig", "VAEConfig", "TokenizerConfig", "FeatureConfig",
           "BaselineConfig", "MODEL_SWITCHES", "ACTION_TRANSFORMER_SWITCHES", "POLICY_KINDS", "RUNTIME_FIELDS",
           "TOKENIZER_AGGREGATIONS"]

#: ``TrainConfig`` fields that do not change what a run learns (where its files are, how it reports):
#: left out of an experiment's run key, and free to change when a run resumes.
RUNTIME_FIELDS = ("dataset", "run_dir", "cache_dir", "progress", "threads", "log_every", "checkpoint_every",
                  "logger", "device", "activation_checkpointing", "fsdp", "eval")
#: The architecture switches allowed in ``[model]``: every built-in kind's (its network class's ``SWITCHES``;
#: :class:`~aed_rl.modules.AEDWorldActionModel`'s hold all of them).
MODEL_SWITCHES = switch_names()
#: The baselines on :class:`~aed_rl.modules.ActionTransformer`: kind -> the switches they take.
ACTION_TRANSFORMER_SWITCHES = {name: tuple(kind.switches) for name, kind in KINDS.items()
                               if kind.switches == ActionTransformer.SWITCHES}
#: The model side of each ablation (the loss side is :func:`~aed_rl.objectives.ablation_loss_config`).
_ABLATION_PREFIX = {"full": "aed", "-MT": "aed", "-VC": "action_only", "-AED": "none"}
#: ``TokenizerConfig.aggregation``: the order of aggregation and FAST tokenization (paper App. H.2).
TOKENIZER_AGGREGATIONS = (AggregationMode.AGG_TOK.value, AggregationMode.TOK_AGG.value)


@dataclass(frozen=True)
class OptimConfig:
    """The optimiser (paper App. C.2 defaults) and the world-model training loop.

    Attributes:
        steps: optimiser steps of the world model.
        batch_size: windows per step (per process under DDP).
        lr, betas, weight_decay: AdamW.
        warmup_fraction, final_lr: linear warm-up, then cosine to ``final_lr``.
        grad_clip: max global gradient norm.
        bf16: autocast the forward to bfloat16.
        zero: shard the optimiser state over DDP processes (``ZeroRedundancyOptimizer``, ZeRO-1).
        ema_decay: keep an exponential moving average of the weights with this decay
            (:mod:`aed_rl.trainers.ema`) and deploy it; 0 turns it off (the paper's recipe).
    """

    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.01
    warmup_fraction: float = 0.1
    final_lr: float = 1e-6
    grad_clip: float = 1.0
    bf16: bool = False
    zero: bool = False
    ema_decay: float = 0.0

    def __post_init__(self) -> None:
        positive("OptimConfig", steps=self.steps, batch_size=self.batch_size, lr=self.lr, grad_clip=self.grad_clip)
        fraction("OptimConfig", warmup_fraction=self.warmup_fraction, ema_decay=self.ema_decay,
                 **{f"betas[{i}]": beta for i, beta in enumerate(self.betas)})
        non_negative("OptimConfig", weight_decay=self.weight_decay, final_lr=self.final_lr)


@dataclass(frozen=True)
class VAEConfig:
    """The small video VAE (stage b); ``R = (S / 2^stages) * (2S / 2^stages)`` tokens per frame.

    Attributes:
        latent_channels: ``c_z``, channels of each latent token.
        width: channels of the first conv stage (doubled per stage, capped at 4x).
        stages: stride-2 down-sampling stages.
        kl_weight: weight of the KL term against the reconstruction loss.
        steps, batch_size, lr: its training (Adam), before it is frozen.
    """

    latent_channels: int = 16
    width: int = 32
    stages: int = 4
    kl_weight: float = 1e-4
    steps: int = 500
    batch_size: int = 32
    lr: float = 1e-3

    def __post_init__(self) -> None:
        positive("VAEConfig", latent_channels=self.latent_channels, width=self.width, stages=self.stages,
                 steps=self.steps, batch_size=self.batch_size, lr=self.lr)
        non_negative("VAEConfig", kl_weight=self.kl_weight)


@dataclass(frozen=True)
class TokenizerConfig:
    """FAST fit (stage a) on the history of every dataset step.

    Attributes:
        scale, min_frequency: FAST's DCT scale and BPE merge threshold.
        aggregation: one of :data:`TOKENIZER_AGGREGATIONS` (paper App. H.2): ``"agg_tok"``
            (the paper's: aggregate each interval into its Eq. 2 endpoint, then tokenize the
            endpoint) or ``"tok_agg"`` (tokenize each interval's ``k`` raw actions jointly; the
            dictionary pools their embeddings). The third App. H.2 variant, an MLP on the
            endpoints instead of tokens, is ``model.action_encoding = "mlp"``.
        pretrained: a directory holding a pretrained FAST tokenizer in the Hugging Face processor layout
            (FAST+'s ``processor_config.json`` and ``tokenizer.json``), used as it is on the normalised
            endpoints instead of fitting one (``scale`` and ``min_frequency`` unused; the dictionary gets the
            tokenizer's vocabulary). Empty: fit FAST on the data.
        absolute_actions: every action dimension keeps its interval's last command in Eq. 2, none is summed
            (for suites whose actions are absolute targets, as the reference code's base setting); False:
            the dataset's ``arm_mask`` dimensions are summed (deltas), the others keep the last command.
    """

    scale: float = 10.0
    min_frequency: int = 1
    aggregation: str = "agg_tok"
    pretrained: str = ""
    absolute_actions: bool = False

    #: Fields added after runs were cached, and the value they had before: left out of the stages'
    #: fingerprints at that value, so existing caches stay valid.
    ADDED_FIELDS = {"pretrained": "", "absolute_actions": False}

    def summed_dimensions(self, arm_mask: Sequence[bool]) -> list[bool]:
        """Per action dimension, whether Eq. 2 sums it over an interval (``arm_mask``, the dataset's) or keeps
        its last command.

        Examples:
            >>> TokenizerConfig(absolute_actions=True).summed_dimensions([True, True, False])
            [False, False, False]
        """
        return [False] * len(arm_mask) if self.absolute_actions else [bool(m) for m in arm_mask]

    def __post_init__(self) -> None:
        positive("TokenizerConfig", scale=self.scale, min_frequency=self.min_frequency)
        if self.aggregation not in TOKENIZER_AGGREGATIONS:
            raise ValueError(f"TokenizerConfig: aggregation={self.aggregation!r}; expected one of "
                             f"{TOKENIZER_AGGREGATIONS} (the MLP encoding is model.action_encoding='mlp')")


@dataclass(frozen=True)
class FeatureConfig:
    """Frozen features (stage c).

    Attributes:
        target_encoder: MT targets ``h``: ``"conv"`` (frozen random conv net) or ``"vae"`` (the VAE latents).
        target_dim: ``d_z`` of the conv encoder.
        target_stages: its stride-2 stages (``B_z = S * 2S / 4^stages``).
        instruction_encoder: ``"hashing"`` (offline, default) or ``"sentence"`` (sentence-transformers).
        text_dim: ``d_c`` of the hashing encoder.
        batch_size: frames per encoder call.
    """

    target_encoder: str = "conv"
    target_dim: int = 32
    target_stages: int = 4
    instruction_encoder: str = "hashing"
    text_dim: int = 64
    batch_size: int = 256

    def __post_init__(self) -> None:
        if self.target_encoder not in ("conv", "vae"):
            raise ValueError(f"FeatureConfig: target_encoder={self.target_encoder!r}; expected 'conv' or 'vae'")
        if self.instruction_encoder not in ("hashing", "sentence"):
            raise ValueError(f"FeatureConfig: instruction_encoder={self.instruction_encoder!r}; "
                             "expected 'hashing' or 'sentence'")
        positive("FeatureConfig", target_dim=self.target_dim, target_stages=self.target_stages,
                 text_dim=self.text_dim, batch_size=self.batch_size)


@dataclass(frozen=True)
class BaselineConfig:
    """Settings of the baselines that the model sizes do not give (``policy="act"`` / ``"diffusion"``): the
    ``[baseline]`` table, one flat ``<kind>_<setting>`` key per setting; each kind reads (and validates) its
    own as a typed object (:meth:`~aed_rl.trainers.policy_kinds.PolicyKind.settings`,
    :meth:`TrainConfig.policy_settings`).

    Attributes:
        act_kl_weight: ``beta`` of ``ACTLoss`` (the ACT paper's 10).
        act_latent_dim: ACT's CVAE latent width.
        act_dropout: dropout in ACT's transformer layers.
        diffusion_steps: DDPM steps ``T`` of ``DiffusionActor`` (training noise levels and reverse chain).
    """

    act_kl_weight: float = 10.0
    act_latent_dim: int = 32
    act_dropout: float = 0.1
    diffusion_steps: int = 100

    def __post_init__(self) -> None:
        table = dataclasses.asdict(self)
        for kind in KINDS.values():
            kind.settings(table)


@dataclass(frozen=True)
class EvalConfig:
    """How ``aed-rl eval`` evaluates a checkpoint (:func:`~aed_rl.collectors.evaluate`): the keys of an
    ``aed-rl eval --config`` file, and the ``[eval]`` table of a training config, which ``aed-rl eval`` takes
    as its defaults for that run's checkpoint.

    Attributes:
        tasks: task names or groups (empty: the checkpoint's training tasks).
        episodes: evaluation episodes per task.
        videos: videos of the first N episodes of each task.
        seed: the evaluation seed.
        task_set_seed: the Meta-World variation set (collection uses 0).
        max_steps: the env's step limit (unset: the env's own).
        execute_steps: actions executed per predicted chunk before replanning (unset: the training config's).
        euler_steps: flow-matching Euler steps per chunk (unset: the training config's).
        workers: processes, with one torch thread each, each stepping ``envs`` envs.
        envs: envs of one task stepped in lockstep per process (1: the sequential path).
        threads: torch threads of the evaluating process.
    """

    tasks: tuple[str, ...] = ()
    episodes: int = 10
    videos: int = 0
    seed: int = 0
    task_set_seed: int = EVAL_TASK_SET_SEED
    max_steps: int | None = None
    execute_steps: int | None = None
    euler_steps: int | None = None
    workers: int = 1
    envs: int = DEFAULT_ENVS
    threads: int = 1

    def __post_init__(self) -> None:
        positive("EvalConfig", episodes=self.episodes, workers=self.workers, envs=self.envs, threads=self.threads,
                 **{name: getattr(self, name) for name in ("max_steps", "execute_steps", "euler_steps")
                    if getattr(self, name) is not None})
        non_negative("EvalConfig", videos=self.videos, seed=self.seed, task_set_seed=self.task_set_seed)


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run.

    Attributes:
        dataset: the demonstration dataset directory.
        run_dir: where checkpoints, logs and the loss curve go.
        cache_dir: stage cache (default: ``<dataset>/cache``).
        policy: a registered policy kind (:mod:`aed_rl.trainers.policy_kinds`; built in:
            :data:`POLICY_KINDS`): ``"aed"`` (the AED world action
            model) or a baseline trained on the same windows and budget:
            ``"flow_matching"`` (action-only flow-matching transformer),
            ``"act"`` (TorchRL's ``ACTModel`` + ``ACTLoss``), ``"diffusion"``
            (TorchRL's ``DiffusionActor`` + ``DiffusionBCLoss``). The baselines
            take their width, depth, heads, horizon and replanning from the
            same :class:`~aed_rl.config.ModelConfig`.
        preset: model size preset (``tiny``, ``cpu``, ``paper``).
        model: overrides of the preset's :class:`~aed_rl.config.ModelConfig`
            fields and the architecture switches :data:`MODEL_SWITCHES` that ``policy``'s network
            takes (AED: all of them; :meth:`switches`).
            With the MT loss, ``horizon`` must equal ``history`` (the windows space
            their frames by ``history / V``, MT's action spans by ``horizon / V``).
        ablation: one of :data:`~aed_rl.objectives.ABLATIONS` (AED only); sets the loss
            side and the model's ``prefix`` (unless ``model.prefix`` is given).
        loss: the objective (``interval_sampler="none"`` = -MT); the flow-matching
            baseline uses its action terms (``action_weight``, ``tau_shift``, time weighting).
            ``loss.tau_shift`` must equal ``model.tau_shift``, the deployed sampler's.
        baseline: the ACT / diffusion settings.
        optim, vae, tokenizer, features: the stages' settings.
        history_dropout: chance that a training window's action history is
            replaced by the empty one of an episode's first step
            (:class:`~aed_rl.data.HistoryDropout`; AED only, default 0: off), against
            the copycat shortcut of imitating from past actions. A prefix that reads no
            past actions (vision-only, -AED) leaves it nothing to drop: no effect.
        seed: seeds every stage.
        threads: ``torch.set_num_threads`` (0: leave torch's default).
        log_every: steps between logged rows / progress-bar updates.
        checkpoint_every: steps between checkpoints (0: at the end only).
        logger: one of :data:`~aed_rl.trainers.run_logging.LOGGERS`, each writing under ``run_dir``: ``"csv"``
            (default), ``"tensorboard"``, ``"wandb"`` (offline), ``"mlflow"`` (a local file store; these two need
            the ``trackers`` extra) or ``"none"``.
        progress: show tqdm bars.
        device: where the stages and the model train (:func:`~aed_rl.devices.resolve_device`: ``"auto"``, the
            default, is the first CUDA GPU when torch sees one, else the CPU). A runtime setting: a run may
            resume on another device, and its checkpoint loads on any.
        activation_checkpointing: recompute each joint transformer layer in backward instead of keeping its
            activations (:class:`~aed_rl.modules.experts.MixtureOfTransformers`): less memory, ~1/3 more
            compute, the same gradients; a runtime setting.
        fsdp: under ``torchrun``, shard parameters, gradients and optimiser state over the processes (FSDP2,
            :mod:`~aed_rl.trainers.sharding`) instead of replicating the model (DDP); the same updates, and
            checkpoints in the same format (a runtime setting: a run may resume under either). Not with
            ``optim.zero``; ignored by a single process.
        eval: the defaults of ``aed-rl eval`` for this run's checkpoint (:class:`EvalConfig`); a runtime
            setting.
    """

    dataset: str = ""
    run_dir: str = "runs/default"
    cache_dir: str = ""
    policy: str = "aed"
    preset: str = "cpu"
    model: dict = field(default_factory=dict)
    ablation: str = "full"
    loss: LossConfig = field(default_factory=LossConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    history_dropout: float = 0.0
    seed: int = 0
    threads: int = 0
    log_every: int = 10
    checkpoint_every: int = 0
    logger: str = "csv"
    progress: bool = True
    device: str = "auto"
    activation_checkpointing: bool = False
    fsdp: bool = False
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        check_device_name(self.device)
        if self.policy not in KINDS:
            raise ValueError(f"TrainConfig: policy={self.policy!r}; expected one of {tuple(KINDS)}")
        kind = self.kind()
        allowed, names = tuple(kind.switches), switch_names()
        switches = sorted(set(self.model) & set(names) - set(allowed))
        if switches or (not kind.reads_history and self.ablation != "full"):
            raise ValueError(f"TrainConfig: ablation={self.ablation!r} and model switches {switches} are AED's; "
                             f"policy={self.policy!r} takes neither"
                             + (f" (its switches: {list(allowed)})" if allowed else ""))
        if not 0.0 <= self.history_dropout <= 1.0:
            raise ValueError(f"TrainConfig: history_dropout={self.history_dropout}; expected a probability in [0, 1]")
        if not kind.reads_history and self.history_dropout:
            raise ValueError(f"TrainConfig: history_dropout is AED's; policy={self.policy!r} sees no past actions")
        aggregation = self.tokenizer.aggregation
        if not kind.reads_history and aggregation != "agg_tok":
            raise ValueError(f"TrainConfig: tokenizer.aggregation={aggregation!r} is AED's (its dictionary input); "
                             f"policy={self.policy!r} sees no past actions")
        if self.model.get("action_encoding") == "mlp" and aggregation != "agg_tok":
            raise ValueError(f"TrainConfig: model.action_encoding='mlp' encodes the aggregated endpoints, so it "
                             f"takes no tokenizer.aggregation={aggregation!r} (leave it 'agg_tok')")
        for old, new in RENAMED_FIELDS.items():
            if old in self.model:
                raise ValueError(f"TrainConfig: model.{old} is now model.{new} (the expert width d_a; the action "
                                 f"size d_f comes from the dataset): rename the key")
        sizes = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = sorted(set(self.model) - sizes - set(names))
        if unknown:
            raise ValueError(f"TrainConfig.model: unknown key(s) {unknown}; valid: ModelConfig fields and "
                             f"{sorted(names)}")
        mc = self.model_config()  # validates the sizes
        if self.ablation not in ABLATIONS:
            raise ValueError(f"TrainConfig: ablation={self.ablation!r}; expected one of {ABLATIONS}")
        self.switches()  # validates the switches' values
        kind.check(self)
        if self.loss.tau_shift != mc.tau_shift:
            raise ValueError(f"TrainConfig: loss.tau_shift={self.loss.tau_shift} (the flow times training samples) "
                             f"must equal model.tau_shift={mc.tau_shift} (the deployed sampler's); set both")
        if self.logger not in LOGGERS:
            raise ValueError(f"TrainConfig: logger={self.logger!r}; expected one of {tuple(LOGGERS)}")
        for name in ("threads", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig: {name} must be >= 0, got {getattr(self, name)}")
        positive("TrainConfig", log_every=self.log_every)

    def kind(self) -> PolicyKind:
        """The registry entry of ``policy``."""
        return KINDS[self.policy]

    def model_config(self) -> ModelConfig:
        """The preset with the ``model`` size overrides applied."""
        names = switch_names()
        return get_preset(self.preset, **{k: v for k, v in self.model.items() if k not in names})

    def model_switches(self) -> dict:
        """The switches a checkpoint saves (``deployment["switches"]``): the ablation's ``prefix`` unless
        ``model.prefix`` is given, then the ``model`` switch keys (every kind saves the prefix; the networks
        take theirs: :meth:`switches`)."""
        switches = {"prefix": _ABLATION_PREFIX[self.ablation]}
        switches.update({k: v for k, v in self.model.items() if k in switch_names()})
        return switches

    def switches(self) -> Switches:
        """The switches ``policy``'s network is built with, validated (of :meth:`model_switches`)."""
        return self.kind().take_switches(self.model_switches())

    def policy_settings(self) -> Any:
        """``policy``'s own typed settings from the ``baseline`` table (``None``: it has none)."""
        return self.kind().settings(dataclasses.asdict(self.baseline))

    def aggregation_mode(self) -> AggregationMode:
        """How the history becomes dictionary input (paper App. H.2): ``MLP`` with
        ``model.action_encoding="mlp"``, else ``tokenizer.aggregation``."""
        if self.model.get("action_encoding") == "mlp":
            return AggregationMode.MLP
        return AggregationMode(self.tokenizer.aggregation)

    def loss_config(self) -> LossConfig:
        """The loss after the ablation (``-MT``, ``-VC``, ``-AED`` drop MT)."""
        return ablation_loss_config(self.ablation, self.loss)

    def replace(self, **changes) -> "TrainConfig":
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)
