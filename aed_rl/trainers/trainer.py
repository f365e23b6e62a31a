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
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule
from tqdm.auto import tqdm

from aed_rl.data import DemonstrationDataset, HistoryDropout
from aed_rl.objectives import total_loss
from aed_rl.trainers.checkpoint import get_rng_state, load_checkpoint, save_checkpoint, set_rng_state
from aed_rl.trainers.configuration import RUNTIME_FIELDS, TrainConfig
from aed_rl.trainers.deployment import deployment_state
from aed_rl.trainers.ema import make_ema
from aed_rl.trainers.distributed import (
    DistInfo,
    barrier,
    init_distributed,
    make_distributed_optimizer,
    optimizer_state,
    wrap_ddp,
)
from aed_rl.trainers.overrides import config_differences, config_to_dict
from aed_rl.trainers.policy_kinds import build_network, make_policy_loss, network_dims
from aed_rl.trainers.run_logging import make_logger, plot_loss_curve
from aed_rl.trainers.schedule import warmup_cosine_schedule
from aed_rl.trainers.stages import PreparedStages, prepare_stages
from aed_rl.trainers.training_buffer import (
    empty_history,
    make_training_buffer,
    make_window_sampler,
    state_normalizer,
)

__all__ = ["train", "train_step", "TrainResult", "RunRefused", "CHECKPOINT_NAME"]

CHECKPOINT_NAME = "checkpoint.pt"


class RunRefused(ValueError):
    """:func:`train` will not run ``cfg``: no (valid) dataset, a checkpoint it would overwrite, or one it cannot
    resume."""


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
    """One update: forward (optionally bf16 autocast), backward, clip, step; returns scalar metrics."""
    device_type = batch.device.type if batch.device is not None else "cpu"
    with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
        out = loss_module(batch)
        loss = total_loss(out)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    metrics = {key: float(value.detach()) for key, value in out.items() if isinstance(key, str) and value.numel() == 1}
    metrics.update(loss=float(loss.detach()), grad_norm=float(grad_norm))
    return metrics


def _log(logger, metrics: dict[str, float], step: int, extra: dict[str, float]) -> None:
    if logger is None:
        return
    for name, value in {**metrics, **extra}.items():
        logger.log_scalar(name, value, step=step)


def _history_dropout(cfg: TrainConfig, model: torch.nn.Module, dataset: DemonstrationDataset,
                     prepared: PreparedStages) -> HistoryDropout | None:
    """``cfg.history_dropout`` over the history the model reads; ``None`` when off or when it reads none
    (vision-only, -AED: nothing to drop)."""
    keys = model.history_keys if cfg.history_dropout else []
    if not keys:
        return None
    features = prepared.history_features()
    return HistoryDropout(empty_history(dataset, {key: features[key] for key in keys}), cfg.history_dropout)


def train(cfg: TrainConfig, *, resume: bool = False, loss_module: LossModule | None = None,
          buffer: ReplayBuffer | None = None) -> TrainResult:
    """Run the stages (cached) and train the world model; write ``<run_dir>/checkpoint.pt``.

    Args:
        cfg: the run's configuration.

    Keyword Args:
        resume: continue from ``<run_dir>/checkpoint.pt`` (model, optimiser, schedule, RNG):
            the next losses equal those of an uninterrupted run. The checkpoint's ``train_seconds``
            counts the loop's seconds over every sitting.
        loss_module: a ``LossModule`` over the network (default: ``cfg.policy``'s,
            :func:`~aed_rl.trainers.policy_kinds.make_policy_loss`);
            it must own the network built here, so pass a factory's result only with ``buffer`` too.
        buffer: any TorchRL buffer whose ``sample()`` gives training windows (default
            :func:`~aed_rl.trainers.training_buffer.make_training_buffer`).
    """
    if not cfg.dataset:
        raise RunRefused("TrainConfig.dataset is empty: give the demonstration dataset's directory")
    info = init_distributed()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    checkpoint_path = run_dir / CHECKPOINT_NAME
    if not resume and info.is_main and checkpoint_path.exists():
        raise RunRefused(f"{checkpoint_path} exists: pass resume=True (--resume) or choose another run_dir")
    saved_state = _resumable_state(checkpoint_path, cfg, info) if resume else None  # refused before any stage runs

    # -- data: cached stages (rank 0 builds, the others then read the cache) and the buffer
    try:
        dataset = DemonstrationDataset(cfg.dataset)
    except ValueError as err:  # missing, interrupted or foreign: its message names the file
        raise RunRefused(str(err)) from err
    if info.is_main:
        prepared = prepare_stages(dataset, cfg)
    barrier(info)
    if not info.is_main:
        prepared = prepare_stages(dataset, cfg)
    states = state_normalizer(dataset)

    # -- model, loss, optimiser, schedule
    seed_everything(cfg.seed)
    dims = network_dims(cfg, dataset, prepared)
    model = build_network(cfg.policy, dataclasses.asdict(cfg.model_config()), dims, switches=cfg.model_switches(),
                          baseline=dataclasses.asdict(cfg.baseline))
    if buffer is None:
        buffer = make_training_buffer(dataset, make_window_sampler(dataset, cfg, prepared, states),
                                      cfg.optim.batch_size, history_dropout=_history_dropout(cfg, model, dataset,
                                                                                             prepared))
    if loss_module is None:
        loss_module = make_policy_loss(cfg, model, dims)
    params = [p for p in loss_module.parameters() if p.requires_grad]
    optimizer = make_distributed_optimizer(params, info, zero=cfg.optim.zero, lr=cfg.optim.lr,
                                           betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
    scheduler = warmup_cosine_schedule(optimizer, cfg.optim.steps, warmup_fraction=cfg.optim.warmup_fraction,
                                       final_lr=cfg.optim.final_lr)
    seed_everything(cfg.seed + info.rank)  # each process samples its own windows and noise
    ema = make_ema(model, cfg.optim.ema_decay) if cfg.optim.ema_decay else None
    start, seconds_before = (_resume(saved_state, checkpoint_path, cfg, prepared.fingerprints, model, optimizer,
                                     scheduler, info, ema) if resume else (0, 0.0))
    forward = wrap_ddp(loss_module, info)
    deployment = deployment_state(cfg, dataset, prepared, dims, states)

    def save(step: int) -> None:
        state = optimizer_state(optimizer, info)
        if info.is_main:
            save_checkpoint(checkpoint_path, step=step, model=model.state_dict(), optimizer=state,
                            scheduler=scheduler.state_dict(), rng=get_rng_state(), config=config_to_dict(cfg),
                            deployment=deployment, fingerprints=prepared.fingerprints, world_size=info.world_size,
                            train_seconds=seconds_before + wait + compute,
                            **({"ema": ema.state_dict()} if ema is not None else {}))

    # -- loop
    logger = make_logger(cfg.logger, run_dir) if info.is_main else None
    result = TrainResult(checkpoint=checkpoint_path, steps=start, parameters=sum(p.numel() for p in params))
    bar = tqdm(range(start, cfg.optim.steps), desc="train", initial=start, total=cfg.optim.steps,
               disable=not (cfg.progress and info.is_main))
    wait = compute = 0.0
    samples = 0
    loss_module.train()
    for step in bar:
        t0 = time.perf_counter()
        batch = buffer.sample()
        t1 = time.perf_counter()
        metrics = train_step(forward, batch, optimizer, params, grad_clip=cfg.optim.grad_clip, bf16=cfg.optim.bf16)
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
    if info.is_main and cfg.logger == "csv":
        plot_loss_curve(run_dir, run_dir / "loss_curve.png", names=("loss", "loss_action_fm", "loss_video_fm"))
    return result


def _resumable_state(path: Path, cfg: TrainConfig, info: DistInfo) -> dict:
    """The checkpoint at ``path``, refused when it was trained with other settings: only
    :data:`RUNTIME_FIELDS` and ``optim.steps`` may change (a longer run continues the cosine schedule
    stretched to the new length)."""
    if not path.exists():
        raise FileNotFoundError(f"resume: {path} not found (nothing to resume; drop --resume)")
    state = load_checkpoint(path)
    differences = {key: values for key, values in config_differences(
        state.get("config", {}), config_to_dict(cfg), config_to_dict(TrainConfig())).items()
        if key.split(".")[0] not in RUNTIME_FIELDS and key != "optim.steps"}
    if differences:
        listed = ", ".join(f"{key}={saved!r} (this run: {now!r})" for key, (saved, now) in differences.items())
        raise RunRefused(f"resume: {path} was trained with {listed}; resume it with its own settings "
                         f"or choose another run_dir")
    saved = state.get("world_size", 1)
    if saved != info.world_size:
        raise RunRefused(f"resume: {path} was written by {saved} process(es), this run has {info.world_size}")
    return state


def _resume(state: dict, path: Path, cfg: TrainConfig, fingerprints: dict, model: torch.nn.Module,
            optimizer: torch.optim.Optimizer, scheduler, info: DistInfo,
            ema: torch.nn.Module | None) -> tuple[int, float]:
    """Load model, optimiser, schedule and RNG from the checkpoint ``state`` (of :func:`_resumable_state`)
    once its stage outputs match ``fingerprints``; returns the step to continue from and the loop seconds
    spent reaching it."""
    if state.get("fingerprints", fingerprints) != fingerprints:
        changed = sorted(k for k in fingerprints if state["fingerprints"].get(k) != fingerprints[k])
        raise RunRefused(f"resume: {path} was trained on other {', '.join(changed)} stage outputs than this "
                         f"run's: is {cfg.dataset} the dataset it was trained on?")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    if ema is not None:
        if "ema" not in state:
            raise RunRefused(f"resume: {path} has no EMA weights, but this run keeps one (optim.ema_decay > 0)")
        ema.load_state_dict(state["ema"])
    if info.rank == 0:
        set_rng_state(state["rng"])
    return int(state["step"]), float(state.get("train_seconds", 0.0))
