"""The steps every fine-tuning method's rounds share: the checks before anything runs, the run's recorded
settings, a round's training (from the previous weights, on the demonstrations mixed with the data so far),
its evaluation on the fixed episodes, and its summary file (written last: a round is finished when it exists).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path

from torch import nn

from aed_rl.collectors import EXPERT_TASKS, METAWORLD_TASKS, evaluate
from aed_rl.config import RENAMED_FIELDS
from aed_rl.data import DatasetWriter, DemonstrationDataset, check_reward
from aed_rl.devices import resolve_device
from aed_rl.files import write_text_atomic
from aed_rl.finetuning.config import FinetuneConfig
from aed_rl.finetuning.extra_data import (
    check_same_layout,
    extra_buffer,
    extra_window_sampler,
    frozen_stages,
    mixed_buffer,
    window_rows,
)
from aed_rl.modules import ChunkPolicy
from aed_rl.trainers import (
    CHECKPOINT_NAME,
    CheckpointError,
    PreparedStages,
    TrainConfig,
    deployed_weights,
    load_checkpoint,
    load_policy,
    make_history_dropout,
    make_training_buffer,
    make_window_sampler,
    prepare_stages,
    state_normalizer,
    train,
)
from aed_rl.trainers.overrides import config_from_dict, config_to_dict
from aed_rl.trainers.policy_kinds import build_network, network_dims

__all__ = ["FinetuneRefused", "GATHER_NAME", "ROUND_NAME", "RUNTIME_SETTINGS", "SETTINGS_NAME", "check_settings",
           "checked_start", "critic_demos", "evaluate_round", "finished", "gather_into", "rollout_writer", "round_windows",
           "sha256", "train_round", "write_round"]

#: A finished round's summary, written last.
ROUND_NAME = "round.json"
SETTINGS_NAME = "finetune.json"
#: A round's dataset statistics, inside the dataset directory (renamed into place with it).
GATHER_NAME = "gather.json"


class FinetuneRefused(ValueError):
    """:func:`finetune` will not start: the checkpoint, its data, a task or the out dir does not fit."""


def checked_start(cfg: FinetuneConfig) -> tuple[TrainConfig, DemonstrationDataset, list[str]]:
    """The checkpoint's training config and demonstrations, and the tasks, refused before any
    rollout when something the method needs is missing."""
    if cfg.method == "demos" and not cfg.budget_from:
        raise FinetuneRefused("method='demos' spends a DAgger run's expert budget: set budget_from to its out dir")
    if not cfg.checkpoint:
        raise FinetuneRefused("FinetuneConfig.checkpoint is empty: give the trained run's checkpoint.pt")
    path = Path(cfg.checkpoint)
    if not path.is_file():
        raise FinetuneRefused(f"{path}: no such checkpoint")
    try:
        state = load_checkpoint(path)
    except CheckpointError as err:
        raise FinetuneRefused(str(err)) from err
    missing = [key for key in ("config", "deployment", "model") if key not in state]
    if missing:
        raise FinetuneRefused(f"{path} lacks {missing}: not the checkpoint of an aed-rl training run")
    saved = state["config"]
    saved = {**saved, "model": {RENAMED_FIELDS.get(k, k): v for k, v in saved.get("model", {}).items()}}
    train_cfg = config_from_dict(TrainConfig, saved, str(path))
    try:
        demos = DemonstrationDataset(train_cfg.dataset)
    except ValueError as err:
        raise FinetuneRefused(f"{path} was trained on {train_cfg.dataset}, which does not load: {err}") from err
    tasks = list(cfg.tasks or state["deployment"]["tasks"])
    for task in tasks:
        if task not in demos.manifest.tasks:
            raise FinetuneRefused(f"task {task!r} is not among the checkpoint's training tasks {demos.manifest.tasks}")
        if task not in EXPERT_TASKS and cfg.method != "critic":
            raise FinetuneRefused(f"task {task!r} has no scripted expert to label or demonstrate it")
        if cfg.method == "dagger" and task not in METAWORLD_TASKS:
            raise FinetuneRefused(f"task {task!r}: its env cannot save and restore its simulator state "
                                  "(only Meta-World's can), so the expert cannot label the learner's states")
    if cfg.method == "demos" and tasks != list(demos.manifest.tasks):
        raise FinetuneRefused("method='demos' collects demonstrations of all the checkpoint's training tasks; "
                              "leave tasks empty")
    if cfg.method == "critic":
        critic_demos(cfg, demos)
    horizon = train_cfg.model_config().horizon
    if cfg.label_horizon not in (0, horizon):
        raise FinetuneRefused(f"label_horizon={cfg.label_horizon}: the labels are the model's chunk targets, "
                              f"of model.horizon={horizon} steps (or 0)")
    return train_cfg, demos, tasks


def critic_demos(cfg: FinetuneConfig, demos: DemonstrationDataset) -> DemonstrationDataset:
    """The demonstrations ``cfg``'s critic learns from (``critic.demos``, or the checkpoint's ``demos``).

    Raises:
        FinetuneRefused: they do not load, are of other tasks, cameras or sizes than ``demos``, or lack what
            ``critic.reward`` reads.
    """
    cc = cfg.critic
    try:
        dataset = DemonstrationDataset(cc.demos) if cc.demos else demos
        check_reward(dataset, cc.reward)
        check_same_layout(dataset, demos)
    except (ValueError, FileNotFoundError) as err:
        setting = f"critic.demos={cc.demos!r}" if cc.demos else f"critic.reward={cc.reward!r}"
        raise FinetuneRefused(f"{setting}: {err}") from err
    return dataset


def sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


#: Settings a rerun may change: they change no result (the files may move; the checkpoint is known by its hash;
#: more rounds continue a run, fewer report its first ones: round r never reads a later round; the noise actor
#: only adds products of its own, which record its settings).
RUNTIME_SETTINGS = ("progress", "out_dir", "threads", "checkpoint", "device", "rounds", "noise_actor")


def check_settings(out: Path, cfg: FinetuneConfig) -> None:
    """Record the run's settings in ``out``, or refuse a rerun under other ones (but
    :data:`RUNTIME_SETTINGS`). Settings added to :class:`FinetuneConfig` after a run was recorded are its at
    their defaults (which keep the earlier behaviour)."""
    def as_recorded(config: FinetuneConfig, checkpoint_sha256: str) -> dict:
        return json.loads(json.dumps({**config_to_dict(config), "checkpoint_sha256": checkpoint_sha256}))

    settings = as_recorded(cfg, sha256(Path(cfg.checkpoint)))
    path = out / SETTINGS_NAME
    if path.exists():
        recorded = json.loads(path.read_text())
        earlier = as_recorded(config_from_dict(FinetuneConfig, {k: v for k, v in recorded.items()
                                                                if k != "checkpoint_sha256"}, str(path)),
                              recorded.get("checkpoint_sha256"))
        earlier = {k: v for k, v in earlier.items() if k not in RUNTIME_SETTINGS}
        settings = {k: v for k, v in settings.items() if k not in RUNTIME_SETTINGS}
        if earlier != settings:
            changed = sorted(k for k in set(earlier) | set(settings) if earlier.get(k) != settings.get(k))
            raise FinetuneRefused(f"{out} holds a fine-tuning run with other settings ({', '.join(changed)}): "
                                  "rerun it with its own, or choose another out_dir")
    else:
        write_text_atomic(path, json.dumps(settings, indent=1))


def train_round(cfg: FinetuneConfig, train_cfg: TrainConfig, demos: DemonstrationDataset,
                 datasets: list[Path], start_from: Path, run_dir: Path, *, solved_only: bool = False,
                 frozen: Mapping[Path, PreparedStages] | None = None) -> dict:
    """Train round ``run_dir`` from ``start_from``'s deployed weights on the demonstrations and ``datasets``
    (``solved_only``: their solved episodes; ``frozen``: their :func:`frozen_stages` where already computed)."""
    tc = cfg.train
    round_cfg = dataclasses.replace(
        train_cfg, run_dir=str(run_dir), threads=cfg.threads, progress=cfg.progress, device=cfg.device,
        checkpoint_every=tc.checkpoint_every,
        optim=dataclasses.replace(train_cfg.optim, steps=tc.steps, lr=tc.lr, warmup_fraction=tc.warmup_fraction,
                                  final_lr=tc.final_lr))
    checkpoint = run_dir / CHECKPOINT_NAME
    if checkpoint.exists() and load_checkpoint(checkpoint).get("step") == tc.steps:
        return {"seconds": 0.0, "steps": tc.steps}
    prepared = prepare_stages(demos, round_cfg, resolve_device(cfg.device))
    dims = network_dims(round_cfg, demos, prepared)
    model = build_network(round_cfg.policy, dataclasses.asdict(round_cfg.model_config()), dims,
                          switches=round_cfg.model_switches(), baseline=dataclasses.asdict(round_cfg.baseline))
    buffer = round_windows(round_cfg, demos, datasets, prepared, round_cfg.optim.batch_size,
                           demo_fraction=tc.demo_fraction, slices=tc.slices, solved_only=solved_only, frozen=frozen,
                           dropout_for=model)
    weights = deployed_weights(load_checkpoint(start_from))
    result = train(round_cfg, resume=checkpoint.exists(), buffer=buffer, initial_weights=weights)
    windows = sum(len(window_rows(DemonstrationDataset(path), solved_only=solved_only)) for path in datasets)
    return {"seconds": result.seconds, "steps": result.steps, "windows": windows}


def round_windows(train_cfg: TrainConfig, demos: DemonstrationDataset, datasets: list[Path], prepared: PreparedStages,
                  batch_size: int, *, demo_fraction: float, slices: int, solved_only: bool = False,
                  frozen: Mapping[Path, PreparedStages] | None = None, dropout_for: nn.Module | None = None):
    """Batches of the policy's training windows: the demonstrations' (``prepared``: the run's stages), mixed
    with ``datasets``' (``solved_only``: their solved episodes; ``frozen``: their :func:`frozen_stages` where
    already computed) at ``demo_fraction``; history dropout as training drops it for the network
    ``dropout_for``, none without it."""
    states = state_normalizer(demos)

    def dropout():
        return None if dropout_for is None else make_history_dropout(train_cfg, dropout_for, demos, prepared)

    demo_buffer = make_training_buffer(demos, make_window_sampler(demos, train_cfg, prepared, states), batch_size,
                                       history_dropout=dropout())
    if not datasets:
        return demo_buffer
    extra = []
    for path in datasets:
        dataset = DemonstrationDataset(path)
        stages = frozen[path] if frozen and path in frozen else frozen_stages(dataset, demos, train_cfg, prepared)
        extra.append(extra_buffer(dataset, extra_window_sampler(dataset, demos, train_cfg, stages, states), batch_size,
                                  history_dropout=dropout(), solved_only=solved_only))
    return mixed_buffer(demo_buffer, extra, demo_fraction=demo_fraction, batch_size=batch_size, slices=slices)


def evaluate_round(cfg: FinetuneConfig, checkpoint: Path, tasks: list[str], out: Path,
                   planner: Callable[[ChunkPolicy], nn.Module] | None = None, planner_settings: dict | None = None) -> dict:
    """The fixed evaluation episodes of ``checkpoint``'s policy (its chunks chosen by ``planner(policy)``, e.g. a
    :class:`~aed_rl.modules.BestOfNPlanner`, when given; ``planner_settings`` name it in the results)."""
    ec = cfg.eval
    policy = load_policy(checkpoint)
    if planner is not None:
        policy.planner = planner(policy)
    summary = evaluate(policy, tasks, ec.episodes_per_task, out_dir=out, seed=ec.seed, task_set_seed=ec.task_set_seed,
                       max_steps=ec.max_steps, workers=ec.workers, envs=ec.envs, progress=cfg.progress, resume=True,
                       policy_settings={"checkpoint_sha256": sha256(checkpoint), **(planner_settings or {})},
                       env_kwargs={"image_size": policy.image_size}, device=cfg.device)
    return {"success": summary["mean_success_rate"], "seconds": summary["seconds"],
            "tasks": {task: value["success_rate"] for task, value in summary["tasks"].items()}}


def rollout_writer(path: Path, demos: DemonstrationDataset, tasks: list[str], cfg: FinetuneConfig, **kind
                   ) -> DatasetWriter:
    """A new dataset at ``path`` for a round's rollouts of ``tasks``: the demonstrations' tasks, cameras and
    sizes, room for every episode at its step limit; ``kind``: ``label_horizon`` or ``rewards``."""
    m, rc = demos.manifest, cfg.rollout
    return DatasetWriter(path, tasks=m.tasks, instructions=m.instructions, cameras=m.cameras, image_size=m.image_size,
                         action_dim=m.action_dim, state_dim=m.state_dim, arm_mask=m.arm_mask,
                         capacity=len(tasks) * rc.episodes_per_task * rc.max_steps, **kind)


def finished(directory: Path) -> dict | None:
    path = directory / ROUND_NAME
    return json.loads(path.read_text()) if path.exists() else None


def write_round(directory: Path, row: dict) -> dict:
    directory.mkdir(parents=True, exist_ok=True)
    write_text_atomic(directory / ROUND_NAME, json.dumps(row, indent=1))
    return row


def gather_into(data: Path, gather: Callable[[Path], dict]) -> None:
    """A round's dataset at ``data`` with its statistics (``GATHER_NAME``): ``gather(work_dir) -> stats``
    writes the dataset into a work directory, renamed to ``data`` with the statistics once both are whole."""
    partial = data.with_name(data.name + ".partial")
    if partial.exists():  # what a killed gather left
        shutil.rmtree(partial)
    stats = gather(partial)
    write_text_atomic(partial / GATHER_NAME, json.dumps(stats, indent=1))
    partial.rename(data)
