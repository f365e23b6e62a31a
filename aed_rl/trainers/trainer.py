"""Offline training of the AED world action model: stages -> buffer -> loss -> AdamW loop -> checkpoint.

:func:`train` reads top to bottom: config, data (the cached stages and the
replay buffer), model, loss, optimiser and schedule, resume, loop, final
checkpoint. ``TrainConfig.policy`` picks the AED model or one of its
baselines (:mod:`aed_rl.trainers.policy_kinds`); all run this same loop. Any
TorchRL buffer with the keys of :mod:`aed_rl.trainers.training_buffer` and any
``LossModule`` whose output has ``loss_*`` terms can be passed in instead of
the defaults.
"""
from __future__ import annotations

import dataclasses
import math
import os
import random
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule
from tqdm.auto import tqdm

from aed_rl.config import RENAMED_FIELDS
from aed_rl.data import DemonstrationDataset, WindowSampler
from aed_rl.devices import resolve_device, to_device
from aed_rl.files import exclusive_directory
from aed_rl.modules.experts import MixtureOfTransformers
from aed_rl.objectives import total_loss
from aed_rl.trainers.checkpoint import CheckpointError, get_rng_state, load_checkpoint, save_checkpoint, set_rng_state
from aed_rl.trainers.configuration import RUNTIME_FIELDS, TrainConfig
from aed_rl.trainers.deployment import deployment_state
from aed_rl.trainers.ema import make_ema
from aed_rl.trainers.distributed import (
    DistInfo,
    barrier,
    init_distributed,
    make_distributed_optimizer,
    optimizer_state,
    process_device,
    wrap_ddp,
)
from aed_rl.trainers.overrides import config_differences, config_to_dict
from aed_rl.trainers.parameter_order import (
    check_state_shapes,
    optimizer_state_in_order,
    parameter_names,
    saved_parameter_names,
)
from aed_rl.trainers.policy_kinds import build_network, make_policy_loss, network_dims
from aed_rl.trainers.sharding import (
    full_model_state,
    full_optimizer_state,
    full_tensor,
    load_optimizer_shards,
    networks_called_apart,
    shard_fsdp,
)
from aed_rl.trainers.run_logging import (
    check_logger,
    close_logger,
    discard_rows_after,
    log_hparams,
    make_logger,
    plot_loss_curve,
    write_config,
)
from aed_rl.trainers.schedule import warmup_cosine_schedule
from aed_rl.trainers.stages import prepare_stages
from aed_rl.trainers.training_buffer import (
    make_history_dropout,
    make_training_buffer,
    make_window_sampler,
    state_normalizer,
)

__all__ = ["train", "train_step", "trained_otherwise", "TrainResult", "RunRefused", "NonFiniteLoss", "CHECKPOINT_NAME"]

CHECKPOINT_NAME = "checkpoint.pt"
#: What a checkpoint needs besides the weights to resume a run.
RESUME_KEYS = ("optimizer", "scheduler", "rng", "config")


class RunRefused(ValueError):
    """:func:`train` will not run ``cfg``: no (valid) dataset, a checkpoint it would overwrite, or one it cannot
    resume, stage settings the dataset's frames do not fit, a batch the dataset or the memory cannot hold, a
    logger whose package is not installed."""


class NonFiniteLoss(ValueError):
    """A step's loss or gradient norm is not finite: training stopped before that step's update (a
    ``ValueError``, like every refusal of bad input: here bad data or settings, found while training)."""


@dataclass
class TrainResult:
    """What :func:`train` leaves behind."""

    checkpoint: Path
    steps: int
    losses: list[float] = field(default_factory=list)  # total loss of each step run in this call
    seconds: float = 0.0
    samples_per_second: float = 0.0
    data_wait_fraction: float = 0.0
    parameters: int = 0  # trainable parameters of the policy


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def train_step(loss_module: torch.nn.Module, batch: TensorDictBase, optimizer: torch.optim.Optimizer,
               params: list[torch.nn.Parameter], *, grad_clip: float = 1.0, bf16: bool = False) -> dict[str, float]:
    """One update: forward (optionally bf16 autocast), backward, clip, step; returns scalar metrics.

    Raises:
        NonFiniteLoss: the loss, a ``loss_*`` term or the gradient norm is NaN or infinite; the optimiser
            has not stepped. Under DDP every process stops at the same step: a non-finite loss on one makes
            the averaged gradients, and so every process's gradient norm, non-finite.
    """
    device_type = batch.device.type if batch.device is not None else "cpu"
    with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
        out = loss_module(batch)
        loss = total_loss(out)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = full_tensor(torch.nn.utils.clip_grad_norm_(params, grad_clip))  # FSDP: the norm over all shards
    metrics = {"loss": float(loss.detach()), **{key: float(value.detach()) for key, value in out.items()
                                                if isinstance(key, str) and value.numel() == 1},
               "grad_norm": float(grad_norm)}
    bad = {name: value for name, value in metrics.items()
           if (name.startswith("loss") or name == "grad_norm") and not math.isfinite(value)}
    if bad:
        raise NonFiniteLoss(f"non-finite {', '.join(f'{name}={value}' for name, value in bad.items())}")
    optimizer.step()
    return metrics


def _log(logger, metrics: dict[str, float], step: int, extra: dict[str, float]) -> None:
    if logger is not None:
        logger.log_metrics({**metrics, **extra}, step=step)  # one row of W&B's history, one call to MLflow


def train(cfg: TrainConfig, *, resume: bool = False, loss_module: LossModule | None = None,
          buffer: ReplayBuffer | None = None, initial_weights: dict | None = None) -> TrainResult:
    """Run the stages (cached) and train the world model; write ``<run_dir>/checkpoint.pt``, and the resolved
    config as ``<run_dir>/config.toml`` before the stages (:mod:`~aed_rl.trainers.run_logging`, with the logs).

    The run holds ``run_dir``'s lock (:func:`~aed_rl.files.exclusive_directory`, rank 0 under DDP)
    from start to end: a second run into it is refused, not interleaved.

    Args:
        cfg: the run's configuration.

    Keyword Args:
        resume: continue from ``<run_dir>/checkpoint.pt`` (model, optimiser, schedule, RNG):
            the next losses equal those of an uninterrupted run, and the CSV log drops the rows
            logged past the checkpoint first. The checkpoint's ``train_seconds`` counts the loop's
            seconds over every sitting.
        loss_module: a ``LossModule`` over the network (default: ``cfg.policy``'s,
            :func:`~aed_rl.trainers.policy_kinds.make_policy_loss`);
            it must own the network built here, so pass a factory's result only with ``buffer`` too.
        buffer: any TorchRL buffer whose ``sample()`` gives training windows (default
            :func:`~aed_rl.trainers.training_buffer.make_training_buffer`).
        initial_weights: the network's state dict to start from instead of its seeded initialisation
            (fine-tuning a trained run: :func:`~aed_rl.trainers.deployed_weights` of its checkpoint); a
            resumed run starts from its own checkpoint instead.

    Raises:
        RunRefused: see the class; raised before any stage runs, except for a batch too large for the
            memory (after the cached stages, before the first batch).
        DirectoryBusy: another run holds ``run_dir``.
        FileNotFoundError: ``resume`` without a checkpoint.
        CheckpointError: ``resume`` from a corrupt checkpoint or one that does not fit this run.
        NonFiniteLoss: a step's loss or gradient norm is not finite; that step's update is not applied and
            the last periodic checkpoint stays as it was.
        DiskFull: a checkpoint did not fit on the disk (the previous one stays).
    """
    if not cfg.dataset:
        raise RunRefused("TrainConfig.dataset is empty: give the demonstration dataset's directory")
    try:
        device = resolve_device(cfg.device)
    except ValueError as err:
        raise RunRefused(str(err)) from None
    info = init_distributed("nccl" if device.type == "cuda" else "gloo")
    with exclusive_directory(cfg.run_dir, "aed-rl train") if info.is_main else nullcontext():
        return _train(cfg, info, process_device(device, info), resume, loss_module, buffer, initial_weights)


def _train(cfg: TrainConfig, info: DistInfo, device: torch.device, resume: bool, loss_module: LossModule | None,
           buffer: ReplayBuffer | None, initial_weights: dict | None) -> TrainResult:
    """:func:`train`'s run, in the locked ``run_dir``, on ``device``."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    checkpoint_path = run_dir / CHECKPOINT_NAME
    if not resume and info.is_main and checkpoint_path.exists():
        raise RunRefused(f"{checkpoint_path} exists: pass resume=True (--resume) or choose another run_dir")
    saved_state = _resumable_state(checkpoint_path, cfg, info) if resume else None  # refused before any stage runs
    try:
        check_logger(cfg.logger)
    except ValueError as err:
        raise RunRefused(str(err)) from None
    sharded = cfg.fsdp and info.enabled
    if cfg.fsdp:
        _check_fsdp(cfg, loss_module)

    # -- data: cached stages (rank 0 builds, the others then read the cache) and the buffer
    try:
        dataset = DemonstrationDataset(cfg.dataset)
    except ValueError as err:  # missing, interrupted or foreign: its message names the file
        raise RunRefused(str(err)) from err
    _check_fits_dataset(cfg, dataset, batch=buffer is None)
    if info.is_main:
        write_config(cfg, run_dir)
        prepared = prepare_stages(dataset, cfg, device)
    barrier(info)
    if not info.is_main:
        prepared = prepare_stages(dataset, cfg, device)
    states = state_normalizer(dataset)

    # -- model, loss, optimiser, schedule
    seed_everything(cfg.seed)
    dims = network_dims(cfg, dataset, prepared)
    model = build_network(cfg.policy, dataclasses.asdict(cfg.model_config()), dims, switches=cfg.model_switches(),
                          baseline=dataclasses.asdict(cfg.baseline))
    if initial_weights is not None and not resume:
        try:
            model.load_state_dict(initial_weights)
        except RuntimeError as err:
            raise RunRefused(f"initial_weights do not fit the network of this config: "
                             f"{' '.join(str(err).split())[:300]}") from err
    model.to(device)  # before the loss (which may share its parameters) and the optimiser see it
    if cfg.activation_checkpointing:
        _checkpoint_activations(model, cfg.policy)
    ema = make_ema(model, cfg.optim.ema_decay) if cfg.optim.ema_decay else None
    if resume:  # whole weights into the whole model, before FSDP shards it
        _load_weights(saved_state, checkpoint_path, prepared.fingerprints, model, ema, cfg.dataset)
    if sharded:
        with torch.random.fork_rng(devices=[]):  # a loss built only to find its networks draws nothing
            networks = networks_called_apart(make_policy_loss(cfg, model, dims), model)
        shard_fsdp(model, networks, ema)
    if buffer is None:
        sampler = make_window_sampler(dataset, cfg, prepared, states)
        _check_batch_memory(cfg, sampler)
        buffer = make_training_buffer(dataset, sampler, cfg.optim.batch_size,
                                      history_dropout=make_history_dropout(cfg, model, dataset, prepared))
    if loss_module is None:
        loss_module = make_policy_loss(cfg, model, dims)
    loss_module.to(device)  # its own buffers (a target encoder, tables)
    params = [p for p in loss_module.parameters() if p.requires_grad]
    optimizer = make_distributed_optimizer(params, info, zero=cfg.optim.zero, lr=cfg.optim.lr,
                                           betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
    scheduler = warmup_cosine_schedule(optimizer, cfg.optim.steps, warmup_fraction=cfg.optim.warmup_fraction,
                                       final_lr=cfg.optim.final_lr)
    seed_everything(cfg.seed + info.rank)  # each process samples its own windows and noise
    names = parameter_names(model, params)
    start, seconds_before = (_resume(saved_state, checkpoint_path, params, names, optimizer, scheduler, info,
                                     sharded) if resume else (0, 0.0))
    forward = loss_module if sharded else wrap_ddp(loss_module, info)
    deployment = deployment_state(cfg, dataset, prepared, dims, states)
    saved_step = start if resume else None  # what checkpoint_path holds

    def save(step: int) -> None:
        nonlocal saved_step
        state = full_optimizer_state(optimizer) if sharded else optimizer_state(optimizer, info)
        weights = full_model_state(model) if sharded else model.state_dict()  # every process gathers
        average = None if ema is None else full_model_state(ema) if sharded else ema.state_dict()
        if info.is_main:
            save_checkpoint(checkpoint_path, step=step, model=weights, optimizer=state,
                            scheduler=scheduler.state_dict(), rng=get_rng_state(), config=config_to_dict(cfg),
                            deployment=deployment, fingerprints=prepared.fingerprints, world_size=info.world_size,
                            train_seconds=seconds_before + wait + compute,
                            **({"parameter_names": names} if names is not None else {}),
                            **({"ema": average} if ema is not None else {}))
        saved_step = step

    # -- loop
    if info.is_main and cfg.logger == "csv":
        discard_rows_after(run_dir, start)  # a killed run's rows past its checkpoint are logged again
    logger = make_logger(cfg.logger, run_dir) if info.is_main else None
    try:
        log_hparams(logger, cfg)
        result = TrainResult(checkpoint=checkpoint_path, steps=start, parameters=sum(p.numel() for p in params))
        bar = tqdm(range(start, cfg.optim.steps), desc="train", initial=start, total=cfg.optim.steps,
                   disable=not (cfg.progress and info.is_main))
        wait = compute = 0.0
        samples = 0
        loss_module.train()
        for step in bar:
            t0 = time.perf_counter()
            batch = to_device(buffer.sample(), device)
            t1 = time.perf_counter()
            try:
                metrics = train_step(forward, batch, optimizer, params, grad_clip=cfg.optim.grad_clip,
                                     bf16=cfg.optim.bf16)
            except NonFiniteLoss as err:
                bar.close()
                kept = (f"{checkpoint_path} keeps step {saved_step}" if saved_step is not None
                        else "no checkpoint was written")
                raise NonFiniteLoss(f"step {step + 1}: {err}; stopped before its update, {kept} (check the data "
                                    f"and optim.lr)") from None
            scheduler.step()
            if ema is not None:
                ema.update_parameters(model)
            t2 = time.perf_counter()
            wait, compute = wait + t1 - t0, compute + t2 - t1
            samples += batch.numel() * info.world_size
            result.losses.append(metrics["loss"])
            result.steps = step + 1
            if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.optim.steps:
                rate = samples / (wait + compute)
                _log(logger, metrics, step + 1, {"lr": scheduler.get_last_lr()[0], "samples_per_second": rate})
                bar.set_postfix(loss=f"{metrics['loss']:.4f}", samples_s=f"{rate:.0f}")
            if cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.optim.steps:
                save(step + 1)
        bar.close()
        save(result.steps)
        elapsed = wait + compute
        result.seconds = elapsed
        if result.losses:
            result.samples_per_second = samples / elapsed
            result.data_wait_fraction = wait / elapsed
    finally:
        close_logger(logger)
    if info.is_main and cfg.logger == "csv":
        plot_loss_curve(run_dir, run_dir / "loss_curve.png", names=("loss", "loss_action_fm", "loss_video_fm"))
    return result


def _checkpoint_activations(model: torch.nn.Module, policy: str) -> None:
    """Turn on activation checkpointing in every joint transformer of ``model``; refused when it has none."""
    joint = [m for m in model.modules() if isinstance(m, MixtureOfTransformers)]
    if not joint:
        raise RunRefused(f"activation_checkpointing: policy={policy!r} has no joint transformer layers to "
                         "recompute (only the AED world model has them)")
    for module in joint:
        module.activation_checkpointing = True


def _check_fits_dataset(cfg: TrainConfig, dataset: DemonstrationDataset, *, batch: bool) -> None:
    """Refuse what the stages or the default buffer (``batch``) would fail on, before any of them runs: stride-2
    stages that do not divide the dataset's frames, a VAE batch larger than its frames, a batch larger than its
    training windows (one per step)."""
    size = dataset.manifest.image_size
    stages = {"vae.stages": cfg.vae.stages}
    if cfg.features.target_encoder == "conv":
        stages["features.target_stages"] = cfg.features.target_stages
    for key, value in stages.items():
        if size % 2**value:
            raise RunRefused(f"{key}={value}: the dataset's {size} px frames are not a multiple of 2**{value}; "
                             f"lower it ({dataset.path})")
    if cfg.vae.batch_size > len(dataset):  # the VAE stage draws its batches from the dataset's frames
        raise RunRefused(f"vae.batch_size={cfg.vae.batch_size} exceeds the {len(dataset)} frames of {dataset.path}; "
                         f"use at most {len(dataset)}")
    if batch and cfg.optim.batch_size > len(dataset):
        raise RunRefused(f"optim.batch_size={cfg.optim.batch_size} exceeds the {len(dataset)} training windows "
                         f"(steps) of {dataset.path}; use at most {len(dataset)}")


def _available_memory() -> int:
    """Bytes of memory available to a new allocation (``MemAvailable`` of ``/proc/meminfo``, else the free
    physical pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def _check_batch_memory(cfg: TrainConfig, sampler: WindowSampler) -> None:
    """Refuse ``optim.batch_size`` when its windows alone (latents, targets, ids, actions: one window, sampled
    without touching the RNG, times the batch, times torchrun's processes on this machine) exceed the available
    memory; the model's activations come on top, so this is a lower bound."""
    processes = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    needed = sampler(torch.zeros(1, dtype=torch.long)).bytes() * cfg.optim.batch_size * processes
    available = _available_memory()
    if needed > available:
        raise RunRefused(f"optim.batch_size={cfg.optim.batch_size}: its windows alone need {needed / 1e9:.3g} GB"
                         f"{f' over {processes} processes' if processes > 1 else ''}, more than the "
                         f"{available / 1e9:.3g} GB of memory available; lower it")


def trained_otherwise(state: dict, cfg: TrainConfig) -> str:
    """How the checkpoint ``state``'s settings differ from ``cfg``'s in what a run learns (all but
    :data:`RUNTIME_FIELDS` and ``optim.steps``), e.g. ``"history_dropout=0.0 (this run: 0.5)"``; ``""`` where
    they do not."""
    saved_config = {**state["config"], "model": {RENAMED_FIELDS.get(k, k): v for k, v in state["config"].get(
        "model", {}).items()}}  # a run from before a ModelConfig field was renamed resumes under the new name
    differences = {key: values for key, values in config_differences(
        saved_config, config_to_dict(cfg), config_to_dict(TrainConfig())).items()
        if key.split(".")[0] not in RUNTIME_FIELDS and key != "optim.steps"}
    return ", ".join(f"{key}={saved!r} (this run: {now!r})" for key, (saved, now) in differences.items())


def _resumable_state(path: Path, cfg: TrainConfig, info: DistInfo) -> dict:
    """The checkpoint at ``path``, refused when it was trained with other settings: only
    :data:`RUNTIME_FIELDS` and ``optim.steps`` may change (a longer run continues the cosine schedule
    stretched to the new length)."""
    if not path.exists():
        raise FileNotFoundError(f"resume: {path} not found (nothing to resume; drop --resume)")
    try:
        state = load_checkpoint(path)
    except CheckpointError as err:
        raise CheckpointError(f"resume: {err}") from err
    missing = [key for key in RESUME_KEYS if key not in state]
    if missing:
        raise CheckpointError(f"resume: {path} lacks {missing}: not the checkpoint of a training run")
    if listed := trained_otherwise(state, cfg):
        raise RunRefused(f"resume: {path} was trained with {listed}; resume it with its own settings "
                         f"or choose another run_dir")
    saved = state.get("world_size", 1)
    if saved != info.world_size:
        raise RunRefused(f"resume: {path} was written by {saved} process(es), this run has {info.world_size}")
    return state


def _load_weights(state: dict, path: Path, fingerprints: dict, model: torch.nn.Module, ema: torch.nn.Module | None,
                  dataset: str) -> None:
    """Load the model's weights and their EMA from the checkpoint ``state`` (of :func:`_resumable_state`) once
    its stage outputs match ``fingerprints``."""
    if state.get("fingerprints", fingerprints) != fingerprints:
        changed = sorted(k for k in fingerprints if state["fingerprints"].get(k) != fingerprints[k])
        raise RunRefused(f"resume: {path} was trained on other {', '.join(changed)} stage outputs than this "
                         f"run's: is {dataset} the dataset it was trained on? (a checkpoint from before "
                         f"the stage fingerprints covered the step data cannot be resumed; it still deploys)")
    if ema is not None and "ema" not in state:
        raise RunRefused(f"resume: {path} has no EMA weights, but this run keeps one (optim.ema_decay > 0)")
    with _unfit_as_checkpoint_error(path):
        model.load_state_dict(state["model"])
        if ema is not None:
            ema.load_state_dict(state["ema"])


def _resume(state: dict, path: Path, params: list[torch.Tensor], names: list[str] | None,
            optimizer: torch.optim.Optimizer, scheduler, info: DistInfo, sharded: bool) -> tuple[int, float]:
    """Load optimiser, schedule and RNG from the checkpoint ``state`` (the weights and their EMA are in already:
    :func:`_load_weights`); the optimiser's moments go to the parameters they were kept for, by name (``names``:
    those of ``params``, the optimiser's, in the model; :mod:`~aed_rl.trainers.parameter_order`), must have their
    shapes, and are cut to this process's shards when ``sharded``.
    Returns the step to continue from and the loop seconds spent reaching it."""
    with _unfit_as_checkpoint_error(path):
        saved = saved_parameter_names(state, names) if names is not None else None
        optimizer_state = state["optimizer"] if saved is None else optimizer_state_in_order(state["optimizer"],
                                                                                            saved, names)
        check_state_shapes(optimizer_state, params)
        if sharded:
            load_optimizer_shards(optimizer, optimizer_state, params)
        else:
            optimizer.load_state_dict(optimizer_state)
        scheduler.load_state_dict(state["scheduler"])
        if info.rank == 0:
            set_rng_state(state["rng"])
    return int(state["step"]), float(state.get("train_seconds", 0.0))


@contextmanager
def _unfit_as_checkpoint_error(path: Path) -> Iterator[None]:
    """A corrupt or unfitting checkpoint entry as one :class:`CheckpointError` naming ``path``."""
    try:
        yield
    except (KeyError, RuntimeError, TypeError, ValueError) as err:  # torch's messages span lines
        raise CheckpointError(f"resume: {path} does not fit this run's model, optimiser or schedule: "
                              f"{' '.join(str(err).split())[:300]}") from err


def _check_fsdp(cfg: TrainConfig, loss_module: LossModule | None) -> None:
    """Refuse what ``fsdp=true`` does not combine with, before any stage runs."""
    if cfg.optim.zero:
        raise RunRefused("fsdp=true shards the optimiser state already: drop optim.zero (ZeRO-1 is DDP's)")
    if loss_module is not None:
        raise RunRefused("fsdp=true builds the loss on the sharded model itself: pass no loss_module")
