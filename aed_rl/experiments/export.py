"""What a report needs of an experiment's runs, copied out of the run directories: small enough to commit.

Runs live on the machine that trained them, and are lost with it. :func:`export_runs` copies, for every
evaluated run of an experiment, the files its report and ``aed-rl compare`` read into ``DEST/runs/<run key>/``
(the layout of ``OUT/runs/``): the run's settings, each evaluation's per-episode log and results, its
fine-tuning rounds' tables and evaluations, and the checkpoint's step and training time
(:data:`TRAINING_NAME`). Checkpoints, datasets and training logs stay behind. Then
``aed-rl experiment NAME --report --out DEST`` rebuilds the report, and ``aed-rl compare`` the paired tests,
without retraining.
"""
from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path

from aed_rl.experiments.pipeline import TRAINING_NAME, checkpoint_step
from aed_rl.experiments.planning import plan_runs
from aed_rl.experiments.spec import ExperimentSpec
from aed_rl.files import write_text_atomic
from aed_rl.trainers import CHECKPOINT_NAME

__all__ = ["export_runs"]

#: The files kept, as patterns under a run directory.
KEPT = ("run.json", "config.toml", "eval-*/episodes.jsonl", "eval-*/results.json", "eval-*/results.md",
        "finetune-*/finetune.json", "finetune-*/rounds.json", "finetune-*/rounds.md", "finetune-*/rounds.png",
        "finetune-*/final-rollouts.json", "finetune-*/round-*/round.json", "finetune-*/round-*/data/gather.json",
        "finetune-*/round-*/eval*/episodes.jsonl", "finetune-*/round-*/eval*/results.json",
        "finetune-*/round-*/eval*/results.md")


def export_runs(spec: ExperimentSpec, out: str | Path, dest: str | Path, *, overrides: Sequence[str] = ()) -> list[Path]:
    """Copy the evaluated runs of ``spec`` under ``out`` (with ``overrides``, as they ran) to ``dest/runs/``;
    returns the run directories written. A run not evaluated yet is skipped, and so is one whose directory is
    already the destination (``dest`` = ``out``)."""
    written = []
    for run in plan_runs(spec, Path(out), overrides=overrides, progress=False):
        if run.cfg is None or not run.eval_dir.joinpath("results.json").exists():
            continue
        source = Path(run.cfg.run_dir)
        target = Path(dest) / "runs" / source.name
        if target.resolve() == source.resolve():  # exported into where it ran: already there
            continue
        for pattern in KEPT:
            for path in sorted(source.glob(pattern)):
                copy = target / path.relative_to(source)
                copy.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(path, copy)
        # where the checkpoint was deleted (and no export record is beside it) the step is unknown: an
        # earlier export's record stays
        if (source / CHECKPOINT_NAME).exists() or (source / TRAINING_NAME).exists():
            step, seconds = checkpoint_step(source / CHECKPOINT_NAME)
            write_text_atomic(target / TRAINING_NAME, json.dumps({"step": step, "train_seconds": seconds}, indent=1))
        written.append(target)
    return written
