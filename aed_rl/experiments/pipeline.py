"""The steps of one run, each cached: collect its dataset, train it to its budget, evaluate it, fine-tune it."""
from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

from aed_rl.experiments.spec import DatasetSpec, EvalSpec
from aed_rl.files import LOCK_NAME, exclusive_directory
from aed_rl.trainers.checkpoint import load_checkpoint
from aed_rl.trainers.configuration import TrainConfig
from aed_rl.trainers.overrides import load_config
from aed_rl.trainers.trainer import CHECKPOINT_NAME, RunRefused, train, trained_otherwise

__all__ = ["collect_dataset", "checkpoint_step", "train_to_budget", "evaluate_checkpoint", "finetune_checkpoint"]

log = logging.getLogger(__name__)


def collect_dataset(spec: DatasetSpec, root: str | Path, *, progress: bool = True) -> Path:
    """``<root>/data-<spec.key()>``, collected unless a complete one is there (an interrupted one is redone)."""
    from aed_rl.collectors import collect_demonstrations
    from aed_rl.data.manifest import MANIFEST_NAME

    path = Path(root) / f"data-{spec.key()}"
    if (path / MANIFEST_NAME).exists():
        log.info("dataset %s exists: reused", path)
        return path
    if path.exists():  # an interrupted collection (the writer refuses it), unless one is still running there
        with exclusive_directory(path, "aed-rl collect"):
            if (path / MANIFEST_NAME).exists():  # finished by another process between the check and the lock
                log.info("dataset %s exists: reused", path)
                return path
            for entry in path.iterdir():
                if entry.name != LOCK_NAME:
                    shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    report = collect_demonstrations(list(spec.resolved_tasks()), spec.episodes_per_task, path,
                                    image_size=spec.image_size, seed=spec.seed, max_steps=spec.max_steps,
                                    action_noise=spec.action_noise, post_success_steps=spec.post_success_steps,
                                    progress=progress)
    log.info("%s", report.table())
    return path


#: An exported run's record of its checkpoint (:func:`~aed_rl.experiments.export.export_runs`), read where the
#: checkpoint itself was left behind.
TRAINING_NAME = "training.json"


def checkpoint_step(checkpoint: Path) -> tuple[int, float | None]:
    """``(step, train_seconds)`` of a checkpoint (an exported run's :data:`TRAINING_NAME` beside it, where it
    was left behind); ``(0, None)`` without either."""
    if not checkpoint.exists():
        exported = checkpoint.with_name(TRAINING_NAME)
        if exported.exists():
            record = json.loads(exported.read_text())
            return int(record["step"]), record["train_seconds"]
        return 0, None
    state = load_checkpoint(checkpoint)
    return int(state["step"]), state.get("train_seconds")


def train_to_budget(cfg: TrainConfig) -> Path:
    """Train ``cfg`` to ``cfg.optim.steps``: skip a finished run (refused if it was trained with other settings),
    resume a checkpointed one; the checkpoint.

    Before it trains, the evaluations and fine-tunings beside the checkpoint (``eval-*``, ``finetune-*``, as
    where a deleted checkpoint is trained again, or an exported run copied back) are of another checkpoint:
    they are renamed ``stale-<time>-<name>``, so that nothing reports or reuses them as this one's."""
    checkpoint = Path(cfg.run_dir) / CHECKPOINT_NAME
    state = load_checkpoint(checkpoint) if checkpoint.exists() else None  # an exported run's record is no checkpoint
    step = int(state["step"]) if state else 0
    if step >= cfg.optim.steps:
        if listed := trained_otherwise(state, cfg):  # the same run key, but a default has changed since
            raise RunRefused(f"{checkpoint} was trained with {listed}; delete it to train this run again")
        log.info("%s is trained (%d steps): reused", checkpoint, step)
        return checkpoint
    if step:
        log.info("resuming %s at step %d/%d", checkpoint, step, cfg.optim.steps)
    moved = time.strftime("%Y%m%dT%H%M%S")
    for path in sorted([*checkpoint.parent.glob("eval-*"), *checkpoint.parent.glob("finetune-*")]):
        aside = path.with_name(f"stale-{moved}-{path.name}")
        log.warning("%s is another checkpoint's, and this one is trained now: moved to %s", path, aside.name)
        path.rename(aside)
    result = train(cfg, resume=checkpoint.exists())
    log.info("trained %d steps, final loss %.4f, %.0f samples/s", result.steps, result.losses[-1],
             result.samples_per_second)
    return result.checkpoint


def evaluate_checkpoint(checkpoint: str | Path, spec: EvalSpec, out_dir: str | Path, *, progress: bool = True,
                        device: str = "auto") -> dict:
    """Evaluate a trained checkpoint on ``spec.tasks`` with its policy on ``device``; writes
    ``out_dir/results.{json,md}`` and logs the success rates to the run's tracker
    (:func:`~aed_rl.trainers.run_logging.log_evaluation`).

    Resumes from the episodes ``out_dir/episodes.jsonl`` logged: ``out_dir`` is the run's, keyed by
    what it learnt and how it is evaluated, so its episodes are this checkpoint's. For the same reason a new
    evaluation takes the episodes that another evaluation beside the checkpoint (``eval-*``) already ran
    (``evaluate(reuse=...)``): 20 episodes a task after 50 run nothing."""
    import torch

    from aed_rl.collectors import evaluate
    from aed_rl.trainers.policy_loading import load_policy
    from aed_rl.trainers.run_logging import log_evaluation

    if not spec.tasks:
        raise ValueError("evaluate_checkpoint: EvalSpec.tasks is empty; name the tasks to evaluate")
    fresh = not (Path(out_dir) / "results.json").exists()  # a finished evaluation is logged once
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small batches of inference gain little from a second thread; workers take the cores
    state = load_checkpoint(checkpoint)  # read once: the policy and the tracker's step
    try:
        policy = load_policy(checkpoint, state=state)
        summary = evaluate(policy, list(spec.tasks), spec.episodes_per_task, out_dir=out_dir, seed=spec.seed,
                           max_steps=spec.max_steps, workers=spec.workers, envs=spec.envs, progress=progress,
                           resume=True, env_kwargs={"image_size": policy.image_size}, device=device,
                           reuse=sorted(p for p in Path(checkpoint).parent.glob("eval-*") if p != Path(out_dir)))
    finally:
        torch.set_num_threads(threads)
    if fresh:
        log_evaluation(checkpoint, summary, state)
    summary["checkpoint"] = str(checkpoint)
    return summary


def finetune_checkpoint(checkpoint: Path, name: str, out_dir: Path, overrides: tuple[str, ...] = (), *,
                        budget_from: Path | None = None, progress: bool = True) -> dict:
    """Fine-tune ``checkpoint`` with the shipped fine-tuning config ``name`` (``aed_rl/configs/finetune/``) and
    ``overrides`` into ``out_dir`` (resumed where a run stopped); ``budget_from``: the DAgger run whose expert
    budget a ``method="demos"`` config spends."""
    from aed_rl.configs import FINETUNE_DIR, find_config
    from aed_rl.finetuning import FinetuneConfig, finetune

    given = [f"checkpoint={checkpoint}", f"out_dir={out_dir}", f"progress={str(progress).lower()}"]
    if budget_from is not None:
        given.append(f"budget_from={budget_from}")
    cfg = load_config(FinetuneConfig, find_config(name, FINETUNE_DIR, what="fine-tuning config"),
                      [*overrides, *given])
    return finetune(cfg)
